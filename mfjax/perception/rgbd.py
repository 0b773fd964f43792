"""Real-robot perception: a depth image and a garment mask to a table-frame point cloud.

  points = from_rgbd(depth, mask, intrinsics, extrinsics)   # float32 [2048, 3]

depth: uint16 millimetres (the RealSense's format; 0 = no reading) or float metres
(NaN / 0 = no reading); mask: the garment's pixels from any segmenter (bool, or 0/1,
or 0/255); intrinsics: {"fx", "fy", "cx", "cy"} or a 3 x 3 matrix; extrinsics: the
camera-to-table transform [4, 4] (camera in OpenCV convention). The masked pixels with
a reading are back-projected, voxel-thinned, cleaned of outliers (statistical: mean
distance to the k nearest neighbours above mean + n_std * std), and downsampled to
`num_points` by farthest-point sampling from a seeded start (deterministic). Host code
(NumPy / SciPy), not jitted: it runs once per observation on the robot.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree


def _intrinsics(intrinsics: Any) -> tuple[float, float, float, float]:
    if isinstance(intrinsics, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in intrinsics]
        if missing:
            raise ValueError(f"from_rgbd: intrinsics lack {missing}")
        vals = [float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy")]
    else:
        k = np.asarray(intrinsics, float)
        if k.shape != (3, 3):
            raise ValueError(f"from_rgbd: intrinsics must be a dict or a 3x3 matrix, got shape {k.shape}")
        vals = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
    if not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
        raise ValueError(f"from_rgbd: bad intrinsics fx, fy, cx, cy = {vals}")
    return tuple(vals)


def _extrinsics(extrinsics: Any) -> np.ndarray:
    t = np.asarray(extrinsics, float)
    if t.shape != (4, 4):
        raise ValueError(f"from_rgbd: extrinsics must be a 4x4 camera-to-table transform, got shape {t.shape}")
    r = t[:3, :3]
    if not np.all(np.isfinite(t)) or np.abs(r @ r.T - np.eye(3)).max() > 1e-4 \
            or abs(np.linalg.det(r) - 1.0) > 1e-4 or np.abs(t[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError("from_rgbd: extrinsics is not a rigid transform (rotation not orthonormal "
                         "or last row not [0, 0, 0, 1])")
    return t


def _depth_metres(depth: Any, depth_scale: float) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"from_rgbd: depth must be a 2-D image [H, W], got shape {d.shape}")
    if np.issubdtype(d.dtype, np.integer):
        if d.min() < 0:
            raise ValueError("from_rgbd: integer depth must be non-negative millimetres")
        out = d.astype(np.float64) * depth_scale
    elif np.issubdtype(d.dtype, np.floating):
        out = d.astype(np.float64)
        finite = out[np.isfinite(out)]
        if finite.size and finite.max() > 20.0:
            raise ValueError(f"from_rgbd: float depth must be metres (max {finite.max():.1f}; "
                             "pass millimetres as uint16)")
        out = np.where(np.isfinite(out), out, 0.0)
    else:
        raise ValueError(f"from_rgbd: depth must be uint16 millimetres or float metres, got {d.dtype}")
    if not np.any(out > 0):
        raise ValueError("from_rgbd: depth is all zero (no readings)")
    return out


def _mask(mask: Any, shape) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[-1] in (1, 3, 4):
        m = m[..., 0]
    if m.shape != tuple(shape):
        raise ValueError(f"from_rgbd: mask shape {m.shape} does not match depth shape {tuple(shape)}")
    m = m > 0 if m.dtype != bool else m
    if not m.any():
        raise ValueError("from_rgbd: mask is empty (no garment pixels)")
    return m


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the mean of its points), [M, 3]."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    sums = np.zeros((counts.shape[0], 3))
    np.add.at(sums, inv, points)
    return sums / counts[:, None]


def remove_outliers(points: np.ndarray, k: int = 16, n_std: float = 2.0) -> np.ndarray:
    """Statistical outlier removal: drops points whose mean distance to their k nearest
    neighbours exceeds the mean of that over all points by n_std standard deviations."""
    if points.shape[0] <= k + 1:
        return points
    d, _ = cKDTree(points).query(points, k=k + 1)
    mean = d[:, 1:].mean(axis=1)
    return points[mean <= mean.mean() + n_std * mean.std()]


def farthest_point_sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices [n] of a farthest-point sample (start: a seeded random point)."""
    m = points.shape[0]
    x, y, z = (np.ascontiguousarray(points[:, i], np.float32) for i in range(3))
    idx = np.empty(n, np.int64)
    i = int(np.random.default_rng(seed).integers(m))
    dist = np.full(m, np.inf, np.float32)
    tmp = np.empty(m, np.float32)
    acc = np.empty(m, np.float32)
    for k in range(n):
        idx[k] = i
        np.subtract(x, x[i], out=acc)
        np.multiply(acc, acc, out=acc)
        np.subtract(y, y[i], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        acc += tmp
        np.subtract(z, z[i], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        acc += tmp
        np.minimum(dist, acc, out=dist)
        i = int(np.argmax(dist))
    return idx


def from_rgbd(depth, mask, intrinsics, extrinsics, *, num_points: int = 2048, seed: int = 0,
              depth_scale: float = 0.001, min_depth: float = 0.1, max_depth: float = 5.0,
              voxel: float = 0.003, outlier_k: int = 16, outlier_std: float = 2.0,
              min_points: int = 64) -> np.ndarray:
    """Table-frame point cloud float32 [num_points, 3] of the masked garment.

    Args:
      depth: [H, W] uint16 (millimetres, times `depth_scale` to metres) or float metres.
      mask: [H, W] garment pixels (bool, 0/1 or 0/255; [H, W, C] takes channel 0).
      intrinsics: {"fx", "fy", "cx", "cy"} (pixels) or 3 x 3 matrix.
      extrinsics: [4, 4] camera-to-table transform (camera: x right, y down, z forward).
      num_points: output size; with fewer cleaned points than that (but >= min_points)
        points repeat (a seeded choice), as a fixed-size network input needs.
      seed: FPS start and padding choice.
      min_depth, max_depth: readings outside are dropped (m).
      voxel: m, voxel thinning before the outlier test (0 disables).
      outlier_k, outlier_std: statistical outlier removal.
    Raises:
      ValueError naming the problem: shape mismatch, empty mask, all-zero depth, no
      reading inside the mask, bad intrinsics/extrinsics, too few points.
    """
    d = _depth_metres(depth, depth_scale)
    m = _mask(mask, d.shape)
    fx, fy, cx, cy = _intrinsics(intrinsics)
    t = _extrinsics(extrinsics)
    sel = m & (d >= min_depth) & (d <= max_depth)
    if not sel.any():
        raise ValueError(f"from_rgbd: no depth reading in [{min_depth}, {max_depth}] m inside the mask")
    v, u = np.nonzero(sel)
    z = d[v, u]
    pc = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    pts = pc @ t[:3, :3].T + t[:3, 3]
    if voxel > 0:
        pts = voxel_thin(pts, voxel)
    pts = remove_outliers(pts, outlier_k, outlier_std)
    if pts.shape[0] < min_points:
        raise ValueError(f"from_rgbd: only {pts.shape[0]} points left after cleaning "
                         f"(need {min_points}); check the mask and depth")
    if pts.shape[0] >= num_points:
        out = pts[farthest_point_sample(pts, num_points, seed)]
    else:
        extra = np.random.default_rng(seed).choice(pts.shape[0], num_points - pts.shape[0])
        out = np.concatenate([pts, pts[extra]])
    return out.astype(np.float32)


def load_recording(root: str | Path) -> dict:
    """A recorded example (`data/perception/`): depth (uint16 mm), mask (bool),
    intrinsics (dict), extrinsics [4, 4], and the garment mesh if present."""
    from PIL import Image

    root = Path(root)
    cam = json.loads((root / "camera.json").read_text())
    out = {"depth": np.asarray(Image.open(root / "depth.png")).astype(np.uint16),
           "mask": np.asarray(Image.open(root / "mask.png")) > 0,
           "intrinsics": cam["intrinsics"], "extrinsics": np.asarray(cam["cam_to_table"], float)}
    if (root / "garment.npz").is_file():
        g = np.load(root / "garment.npz")
        out.update(vertices=g["vertices"], faces=g["faces"])
    return out
