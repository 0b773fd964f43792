"""The arm's links as capsules: table clearance, and cloth pushed out of the links.

`capsules(arm, mount, q)` gives the cloth-collision capsules in the table frame;
`push_out_of_capsules(x, p0, p1, radius)` projects cloth vertices out of them (a position
projection the simulator's substep can call after its constraint solve, like the table).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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
