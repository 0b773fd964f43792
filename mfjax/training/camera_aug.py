"""Camera-view augmentation of stored trajectories: train the CVAE on what the D435 sees.

The closed loop's `observe="camera"` gives the planner a partial cloud: the top-down
camera sees only the garment's upper surface, with depth noise (`mfjax.perception`).
The dataset stores 2048 sampled points per frame (no mesh), so the augmentation models
the camera on the observation frame's points (`perception.points.visible_points`):

1. the points hidden from the camera (under other layers) are dropped;
2. the kept points of the observation get the camera's depth noise along their pixel
   rays (`perception.points.depth_noise_points`, the renderer's noise model);
3. the cloud is resampled back to N points: a hidden slot takes a copy of a random
   visible point, its whole trajectory (frames 1.. are the clean future of that same
   point), so every input point keeps its own target.

Pure, static-shaped, explicit key: jit it and vmap it over a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax import geometry
from mfjax.perception.camera import Camera, d435
from mfjax.perception.points import depth_noise_points, visible_points


def fill_from_visible(key: jax.Array, visible: jax.Array) -> jax.Array:
    """int32 [N] source slot per slot: itself where visible [N], else a uniformly random
    visible slot (the r-th visible slot is where the running count of visible slots
    first exceeds r: no [N, N] categorical draw). Needs one visible slot at least."""
    n = visible.shape[0]
    num_visible = jnp.maximum(jnp.sum(visible.astype(jnp.int32)), 1)
    rank = jnp.minimum((jax.random.uniform(key, (n,)) * num_visible).astype(jnp.int32),
                       num_visible - 1)
    donors = geometry.searchsorted(jnp.cumsum(visible, dtype=jnp.int32), rank + 1, side="left")
    return jnp.where(visible, jnp.arange(n), donors).astype(jnp.int32)


def camera_view(traj: jax.Array, key: jax.Array, cam: Camera | None = None, *,
                noise: bool = True, **visibility_kwargs):
    """One trajectory [M, N, 3] (table frame, frame 0 = the observation) as the camera
    would give it.

    Args:
      traj: float32 [M, N, 3].
      key: PRNG key (noise and resampling).
      cam: the camera (default `d435()`: top-down from 1.1 m above the table's origin,
        where garments are centred).
      noise: add the depth noise to the observation (frame 0).
      **visibility_kwargs: to `visible_points` (radius, tol, slope, radius_factor).
    Returns:
      (traj float32 [M, N, 3]: slot i is the trajectory of point src[i], frame 0 with
       noise; src int32 [N]; visible bool [N], the points the camera sees).
    """
    cam = d435() if cam is None else cam
    k_noise, k_fill = jax.random.split(key)
    visible = visible_points(cam, traj[0], **visibility_kwargs)
    src = fill_from_visible(k_fill, visible)
    out = traj[:, src]
    if noise:
        out = out.at[0].set(depth_noise_points(cam, k_noise, out[0]))
    return out, src, visible


def camera_augment(traj: jax.Array, key: jax.Array, prob: float, cam: Camera | None = None,
                   **kwargs) -> jax.Array:
    """`camera_view(traj)` with probability `prob`, else `traj` unchanged ([M, N, 3])."""
    k_apply, k_view = jax.random.split(key)
    view, _, _ = camera_view(traj, k_view, cam, **kwargs)
    return jnp.where(jax.random.uniform(k_apply) < prob, view, traj)
