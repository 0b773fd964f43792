"""A pinhole depth camera (OpenCV convention: x right, y down, z forward), table frame.

`Camera` holds the intrinsics (fx, fy, cx, cy in pixels; a pixel's centre is at integer
(u, v)) and `cam_to_table` [4, 4], the camera's pose in the table frame (metres, z up).
`d435()` is a RealSense D435 depth stream at 640 x 480 (fx = fy = 615 px, about its
87 x 58 deg field of view at that resolution) looking straight down from 1.1 m.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Camera:
    """fx, fy, cx, cy: float32 [] (pixels); cam_to_table: float32 [4, 4];
    width, height: static image size in pixels."""

    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array
    cam_to_table: jax.Array
    width: int = struct.field(pytree_node=False, default=640)
    height: int = struct.field(pytree_node=False, default=480)

    def intrinsics(self) -> dict:
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx),
                "cy": float(self.cy), "width": self.width, "height": self.height}

    def matrix(self) -> np.ndarray:
        return np.array([[float(self.fx), 0, float(self.cx)], [0, float(self.fy), float(self.cy)],
                         [0, 0, 1]])


def top_down_pose(height: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """cam_to_table [4, 4] of a camera at (x, y, height) looking down, image x along the
    table's +x and image y along the table's -y (the garment's hem at the image bottom)."""
    t = np.eye(4)
    t[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    t[:3, 3] = (x, y, height)
    return t


def d435(height: float = 1.1, width: int = 640, image_height: int = 480,
         cam_to_table: np.ndarray | None = None) -> Camera:
    """A D435 depth camera, top-down at `height` m (fx = fy = 615 px at 640 x 480, scaled
    with the resolution; principal point at the image centre)."""
    s = width / 640.0
    pose = top_down_pose(height) if cam_to_table is None else np.asarray(cam_to_table, float)
    return Camera(fx=jnp.float32(615.0 * s), fy=jnp.float32(615.0 * s),
                  cx=jnp.float32((width - 1) / 2), cy=jnp.float32((image_height - 1) / 2),
                  cam_to_table=jnp.asarray(pose, jnp.float32), width=width, height=image_height)


def to_camera(cam: Camera, points: jax.Array) -> jax.Array:
    """Table-frame points [..., 3] to camera-frame points [..., 3]."""
    r, t = cam.cam_to_table[:3, :3], cam.cam_to_table[:3, 3]
    return (points - t) @ r


def project(cam: Camera, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Table-frame points [N, 3] to pixel coordinates uv [N, 2] and depth z [N] (m)."""
    pc = to_camera(cam, points)
    z = pc[:, 2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    return jnp.stack([cam.fx * pc[:, 0] / zs + cam.cx, cam.fy * pc[:, 1] / zs + cam.cy], -1), z


def pixel_rays(cam: Camera) -> jax.Array:
    """Camera-frame directions [H, W, 3] with z = 1 through every pixel centre."""
    v, u = jnp.meshgrid(jnp.arange(cam.height, dtype=jnp.float32),
                        jnp.arange(cam.width, dtype=jnp.float32), indexing="ij")
    return jnp.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, jnp.ones_like(u)], -1)


def backproject(cam: Camera, depth: jax.Array) -> jax.Array:
    """Depth [H, W] (m, along the optical axis) to table-frame points [H, W, 3]."""
    pc = pixel_rays(cam) * depth[..., None]
    return pc @ cam.cam_to_table[:3, :3].T + cam.cam_to_table[:3, 3]
