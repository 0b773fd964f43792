"""The arm's links as capsules: table clearance, and cloth pushed out of the links.

`capsules(arm, mount, q)` gives the cloth-collision capsules in the table frame;
`push_out_of_capsules(x, p0, p1, radius)` projects cloth vertices out of them (a position
projection the simulator's substep can call after its constraint solve, like the table).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mfjax.robot.arm import Arm, Mount, frames


def _geom_capsules(arm: Arm, mount: Mount, q: jax.Array, geoms: tuple):
    f = frames(arm, q)
    ids = np.asarray(geoms, np.int32)
    centre = f.geom_pos[ids]                         # [L, 3]
    axis = f.geom_rot[ids][:, :, 2]
    half = arm.model.geom_size[ids, 1]
    radius = arm.model.geom_size[ids, 0]
    p0 = mount.to_table(centre - axis * half[:, None])
    p1 = mount.to_table(centre + axis * half[:, None])
    return p0, p1, radius


def capsules(arm: Arm, mount: Mount, q: jax.Array):
    """Cloth-collision capsules of the arm at q [6]: (p0 [L, 3], p1 [L, 3], radius [L]),
    table frame, L = len(arm.cloth_geoms) (the links and the palm; not the fingers)."""
    return _geom_capsules(arm, mount, q, arm.cloth_geoms)


def camera_capsules(arm: Arm, mount: Mount, q: jax.Array):
    """Every capsule of the arm at q [6] (links, palm and fingers): what a camera above
    sees of it. (p0 [L, 3], p1 [L, 3], radius [L]), table frame."""
    m = arm.mj_model
    ids = tuple(i for i in range(m.ngeom) if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_CAPSULE
                and m.geom_bodyid[i] > 0)
    return _geom_capsules(arm, mount, q, ids)


def table_clearance(arm: Arm, mount: Mount, q: jax.Array, table_height: float = 0.0) -> jax.Array:
    """Lowest surface point of the table-checked capsules above z = table_height, m
    (negative: a link is in the table)."""
    p0, p1, r = _geom_capsules(arm, mount, q, arm.table_geoms)
    low = jnp.minimum(p0[:, 2], p1[:, 2]) - r
    return jnp.min(low) - table_height


def closest_on_segments(x: jax.Array, p0: jax.Array, p1: jax.Array) -> jax.Array:
    """Closest points [V, L, 3] on the segments p0 -> p1 [L, 3] to the points x [V, 3]."""
    ab = p1 - p0
    t = jnp.einsum("vld,ld->vl", x[:, None, :] - p0[None], ab) / jnp.maximum(
        jnp.sum(ab * ab, axis=-1), 1e-12)
    return p0[None] + jnp.clip(t, 0.0, 1.0)[..., None] * ab[None]


def push_out_of_capsules(x: jax.Array, p0: jax.Array, p1: jax.Array, radius: jax.Array,
                         movable: jax.Array | None = None, margin: float = 0.0) -> jax.Array:
    """Moves every movable point that is inside a capsule to its surface (+ margin).

    Args:
      x: float32 [V, 3] cloth positions.
      p0, p1: float32 [L, 3] capsule segment ends; radius: float32 [L].
      movable: bool [V] (e.g. inverse mass > 0, so held vertices stay with their
        gripper); default all.
      margin: m, extra clearance (the cloth's thickness).
    Returns:
      float32 [V, 3]. Capsules are applied one after another (Gauss-Seidel), so a point
      in two overlapping capsules ends outside the last one and, where they do not
      overlap at the result, outside both.
    """
    rr = radius + margin

    def one(xx, cap):
        a, b, r = cap
        c = closest_on_segments(xx, a[None], b[None])[:, 0]
        v = xx - c
        d2 = jnp.sum(v * v, axis=-1)
        inside = d2 < r * r
        d = jnp.sqrt(jnp.maximum(d2, 1e-20))
        # A point on the axis itself goes up (+z), the likely way out for cloth below.
        n = jnp.where((d > 1e-9)[:, None], v / d[:, None], jnp.array([0.0, 0.0, 1.0]))
        moved = c + n * r
        if movable is not None:
            inside = inside & movable
        return jnp.where(inside[:, None], moved, xx), None

    x, _ = jax.lax.scan(one, x, (p0, p1, rr))
    return x


def capsule_mesh(p0, p1, radius, segments: int = 8):
    """A triangle mesh of the capsules' cylinders (for drawing the arm in the garment's
    renders): vertices float32 [L * 2 * segments, 3] and faces int32 [L * 4 * (segments - 1), 3]
    (sides and flat end caps; the topology depends only on L and segments, so the faces
    are fixed over an animation). NumPy or JAX inputs p0, p1 [L, 3], radius [L]."""
    xp = jnp if isinstance(p0, jax.Array) else np
    p0, p1, radius = xp.asarray(p0), xp.asarray(p1), xp.asarray(radius)
    axis = p1 - p0
    axis = axis / xp.maximum(xp.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    helper = xp.where(xp.abs(axis[:, 2:3]) < 0.9, xp.asarray([[0.0, 0.0, 1.0]]), xp.asarray([[1.0, 0.0, 0.0]]))
    u = xp.cross(axis, helper)
    u = u / xp.linalg.norm(u, axis=-1, keepdims=True)
    w = xp.cross(axis, u)
    ang = xp.arange(segments) * (2 * np.pi / segments)
    ring = (xp.cos(ang)[None, :, None] * u[:, None] + xp.sin(ang)[None, :, None] * w[:, None]) * radius[:, None, None]
    verts = xp.concatenate([p0[:, None] + ring, p1[:, None] + ring], axis=1).reshape(-1, 3)
    n = segments
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    fan = np.arange(1, n - 1)
    caps = np.concatenate([np.stack([np.zeros_like(fan), fan + 1, fan], 1),
                           np.stack([np.full_like(fan, n), n + fan, n + fan + 1], 1)])
    one = np.concatenate([side, caps])
    faces = (one[None] + (2 * n * np.arange(p0.shape[0]))[:, None, None]).reshape(-1, 3)
    return verts.astype(xp.float32), faces.astype(np.int32)
