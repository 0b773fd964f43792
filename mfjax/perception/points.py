"""What the top-down camera sees of a point cloud (no mesh): visibility and depth noise.

The dataset stores sampled points, not meshes, so the camera's view of a stored frame is
modelled on the points themselves: a point is hidden when another point lies in front
of it (nearer the camera) close to its pixel ray, by more than the surface's own relief.
In the camera frame (`camera.to_camera`: z is the depth along the optical axis) point q
hides point p when

  d(p, q) = z_p * |(x_q / z_q, y_q / z_q) - (x_p / z_p, y_p / z_p)| < radius   and
  z_q < z_p - (tol + slope * d(p, q)),

d being the distance, at p's depth, between p and q's pixel ray. The `slope` term keeps a
surface sloping towards the camera (up to ~slope rise per run) from hiding itself; the
layers of a flat garment lie ~4 to 12 mm apart (the simulator's collision distance is
12 mm; they meet at the seams), so points of a covered layer are hidden. `radius`
defaults to 1.25 x the cloud's own point spacing (the median lateral distance from each
point to its nearest neighbour at the same depth): a covered point lies within about one
spacing of a covering point even where the sample (2048 of ~2000 vertices, drawn with
replacement as the dataset does) missed the vertex right above it. Steep surfaces (a
hanging flap) count as hidden below their top edge, as the pixels a camera spends on
them are few. The defaults were set against the mesh renderer's visibility of the
vertices (`tests/test_perception.py`): 99 % of the points agree on a flat T-shirt.

Brute force over all pairs: O(N^2) per cloud (2048 points: 4 M pairs; a fused
reduction under jit, batch it with vmap).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.perception.camera import Camera, to_camera
from mfjax.perception.raster import depth_noise_sigma


def _pairs(cam: Camera, points: jax.Array):
    pc = to_camera(cam, points.astype(jnp.float32))
    z = pc[:, 2]
    ray = pc[:, :2] / jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)[:, None]   # [N, 2] pixel ray
    diff = ray[None, :, :] - ray[:, None, :]                             # [p, q, 2]
    lateral = z[:, None] * jnp.sqrt(jnp.sum(diff * diff, axis=-1) + 1e-20)  # [p, q] at p's depth
    dz = z[:, None] - z[None, :]                                         # > 0: q is nearer
    return lateral, dz


def point_spacing(cam: Camera, points: jax.Array, mask: jax.Array | None = None,
                  tol: float = 0.002) -> jax.Array:
    """float32 []: the median lateral distance (m) from each point to its nearest
    distinct neighbour within `tol` of its depth (one layer's point spacing)."""
    n = points.shape[0]
    mask = jnp.ones(n, bool) if mask is None else mask
    return _spacing(*_pairs(cam, points), mask, tol)


def _spacing(lateral, dz, mask, tol):
    same = (jnp.abs(dz) < tol) & (lateral > 1e-5) & mask[None, :] & mask[:, None]
    nn = jnp.min(jnp.where(same, lateral, jnp.inf), axis=1)
    ok = mask & jnp.isfinite(nn)
    # Median of the valid entries: invalid ones sort to the end.
    srt = jnp.sort(jnp.where(ok, nn, jnp.inf))
    count = jnp.sum(ok.astype(jnp.int32))
    return jnp.where(count > 0, srt[jnp.maximum(count - 1, 0) // 2], 0.01)


def visible_points(cam: Camera, points: jax.Array, *, radius: float | jax.Array | None = None,
                   tol: float = 0.002, slope: float = 0.3, radius_factor: float = 1.25,
                   mask: jax.Array | None = None) -> jax.Array:
    """bool [N]: the points [N, 3] (table frame) the camera sees (see the module doc).

    Args:
      cam: the Camera (e.g. `d435()`).
      points: float32 [N, 3]; mask: bool [N] real points (padding neither sees nor hides).
      radius: m, lateral reach of a hiding point; default radius_factor x `point_spacing`.
      tol, slope: a nearer point hides only when nearer by more than tol + slope * d.
    Returns:
      bool [N]; the point nearest the camera is always visible.
    """
    n = points.shape[0]
    mask = jnp.ones(n, bool) if mask is None else mask
    lateral, dz = _pairs(cam, points)
    if radius is None:
        radius = radius_factor * _spacing(lateral, dz, mask, tol)
    hides = (lateral < radius) & (dz > tol + slope * lateral) & mask[None, :]
    return mask & ~jnp.any(hides, axis=1)


def depth_noise_points(cam: Camera, key: jax.Array, points: jax.Array, **noise_kwargs) -> jax.Array:
    """Points [N, 3] moved along their pixel rays by the camera's depth noise
    (`raster.depth_noise_sigma` of their depth): what back-projecting a noisy depth
    image gives at those pixels."""
    pc = to_camera(cam, points.astype(jnp.float32))
    z = pc[:, 2]
    noisy = z + depth_noise_sigma(z, **noise_kwargs) * jax.random.normal(key, z.shape)
    scale = noisy / jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    pc = pc * scale[:, None]
    return pc @ cam.cam_to_table[:3, :3].T + cam.cam_to_table[:3, 3]
