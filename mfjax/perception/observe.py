"""The simulated observation: render the garment, add depth noise, back-project the
garment pixels, sample a fixed-size partial point cloud. Pure JAX, static shapes: jit it
and vmap it over garments (the closed loop's `--observe camera`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfjax.perception.camera import Camera, backproject
from mfjax.perception.raster import add_depth_noise, render_capsules, render_depth


def sample_masked_points(key: jax.Array, points: jax.Array, mask: jax.Array, num_points: int):
    """num_points [N, 3] drawn uniformly without replacement from points [H, W, 3] where
    mask [H, W]; with fewer masked pixels than N, they repeat (cycled).

    Returns (points float32 [N, 3], count int32 [], the number of masked pixels)."""
    flat = points.reshape(-1, 3)
    m = mask.reshape(-1)
    count = jnp.sum(m.astype(jnp.int32))
    score = jnp.where(m, jax.random.gumbel(key, m.shape), -jnp.inf)
    _, order = jax.lax.top_k(score, num_points)
    idx = order[jnp.arange(num_points) % jnp.maximum(jnp.minimum(count, num_points), 1)]
    return flat[idx], count


def observe(cam: Camera, vertices: jax.Array, faces: jax.Array, key: jax.Array, *,
            num_points: int = 2048, noise: bool = True, tile: int = 16,
            face_mask: jax.Array | None = None, table_height: float = 0.0,
            occluders=None):
    """Partial point cloud of what the camera sees of the garment.

    Args:
      cam: Camera (e.g. `d435()`).
      vertices: float32 [V, 3]; faces: int32 [F, 3] (face_mask bool [F] for padding).
      key: PRNG key (noise and sampling).
      occluders: optional capsules (p0 [L, 3], p1 [L, 3], radius [L]) between the camera
        and the garment (the arms' links, `robot.camera_capsules`): the camera sees them,
        and the garment mask (a segmenter's) excludes their pixels, so the garment under
        them is not observed.
    Returns:
      (points float32 [num_points, 3] table frame, count int32 [] garment pixels seen,
       overflow bool [] a triangle exceeded the raster tile).
    """
    k_noise, k_pick = jax.random.split(key)
    depth, mask, overflow = render_depth(cam, vertices, faces, face_mask, tile=tile,
                                         table_height=table_height)
    if occluders is not None:
        arm = render_capsules(cam, *occluders)
        mask = mask & (depth < arm)
        depth = jnp.minimum(depth, arm)
    if noise:
        depth = add_depth_noise(k_noise, depth)
    pts = backproject(cam, depth)
    points, count = sample_masked_points(k_pick, pts, mask, num_points)
    return points, count, overflow


@struct.dataclass
class CameraTrace:
    """What the closed loop's camera saw (`LoopConfig(observe="camera")`), one garment.

    points: float32 [S, R, N, 3], the observed cloud of every plan (table frame).
    count: int32 [S, R], garment pixels seen.
    overflow: bool [], a triangle exceeded the raster tile in some observation.
    """

    points: jax.Array
    count: jax.Array
    overflow: jax.Array


def nearest_point(points: jax.Array, queries: jax.Array) -> jax.Array:
    """int32 [Q]: index of the point [N, 3] nearest to each query [Q, 3] (the observed
    point that stands for a held grasp: camera clouds have no fixed correspondence)."""
    d2 = jnp.sum((points[None, :, :] - queries[:, None, :]) ** 2, axis=-1)
    return jnp.argmin(d2, axis=1).astype(jnp.int32)
