"""Pictures of garments, point clouds and simulator rollouts (matplotlib Agg + Pillow).

Meshes are drawn with our own orthographic projection and a painter's sort into a
`PolyCollection` (much faster than mplot3d): `view="top"` looks straight down the -z axis
(x right, y up, the garment frame), `view="oblique"` looks from in front of the hem, slightly
to the right, 50 degrees above the table. GIFs are written frame by frame with one reused figure.

Functions:
  render_garment(garment, path, views=("top", "oblique"))  PNG, keypoints marked
  render_grid(garments, path, ncols)                        PNG, top views
  render_points_gif(frames [T, N, 3], path)                 GIF of point clouds
  render_mesh_gif(vertices [T, V, 3], faces [F, 3], path)   GIF of a mesh rollout
  render_contact_sheet(clouds, path, titles)                PNG of point clouds
"""

from __future__ import annotations

import os
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from PIL import Image  # noqa: E402

_FRONT = np.array([0.33, 0.55, 0.85])
_BACK = np.array([0.85, 0.55, 0.35])
_SEAM = np.array([0.35, 0.35, 0.35])
_OVERLAY = np.array([0.62, 0.62, 0.66])
_VIEWS = ("top", "oblique", "side")


def _view_matrix(view: str, elev_deg: float = 50.0, azim_deg: float = -75.0) -> np.ndarray:
    """3x3 rotation R: rows are the screen x, screen y and towards-viewer axes."""
    if view == "top":
        return np.eye(3)
    if view == "side":
        return np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    if view != "oblique":
        raise ValueError(f"unknown view {view!r}; expected one of {_VIEWS}")
    az, el = np.radians(azim_deg), np.radians(elev_deg)
    # Camera direction (from the scene towards the camera).
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross([0.0, 0.0, 1.0], d)
    right /= np.linalg.norm(right)
    up = np.cross(d, right)
    return np.stack([right, up, d])


def _project(points: np.ndarray, view: str) -> tuple[np.ndarray, np.ndarray]:
    """Screen xy [N, 2] and depth towards the viewer [N]."""
    q = np.asarray(points, np.float64) @ _view_matrix(view).T
    return q[:, :2], q[:, 2]


def _shaded_faces(vertices, faces, view, base_colors=None, edge=False):
    """Polygons [F, 3, 2] in painter's order and their RGB colours."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    xy, depth = _project(v, view)
    order = np.argsort(depth[f].mean(axis=1), kind="stable")
    f = f[order]
    tri = v[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-20)
    light = _view_matrix(view)[2] + np.array([0.3, 0.5, 0.6])
    light /= np.linalg.norm(light)
    shade = 0.55 + 0.45 * np.abs(nrm @ light)
    if base_colors is None:
        base = np.tile(_FRONT, (len(f), 1))
    else:
        base = np.asarray(base_colors, np.float64)[order]
    return xy[f], np.clip(base * shade[:, None], 0, 1)


def _garment_face_colors(garment) -> np.ndarray:
    layer = np.asarray(garment.layer)
    fl = layer[np.asarray(garment.faces)]
    # A face is a back-panel face if any of its vertices is a back vertex.
    is_back = (fl == 0).any(axis=1)
    return np.where(is_back[:, None], _BACK[None], _FRONT[None])


def _draw_mesh(ax, vertices, faces, view, colors=None, linewidth=0.1):
    polys, col = _shaded_faces(vertices, faces, view, colors)
    pc = PolyCollection(polys, facecolors=col, edgecolors=(0, 0, 0, 0.25) if linewidth else "none",
                        linewidths=linewidth)
    ax.add_collection(pc)
    return pc


def _frame_axes(ax, xy: np.ndarray, pad: float = 0.05):
    lo, hi = xy.min(0), xy.max(0)
    span = max(float((hi - lo).max()), 1e-3)
    c = 0.5 * (lo + hi)
    r = 0.5 * span * (1 + pad)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _check_out(path) -> str:
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    return path


def render_garment(garment, path, views: Sequence[str] = ("top", "oblique"),
                   size_px: int = 600, keypoints: bool = True, title: str | None = None) -> str:
    """Draws one garment, one panel per view, keypoints marked and labelled.

    Front-panel faces are blue, back-panel faces orange (seen only from below/sides).
    Args:
      garment: a `Garment`.
      path: output PNG path.
      views: any of "top", "oblique", "side".
      size_px: pixel size of each (square) view panel.
    Returns the path written.
    """
    path = _check_out(path)
    views = tuple(views)
    if not views:
        raise ValueError("views must name at least one view")
    dpi = 100
    fig, axes = plt.subplots(1, len(views), figsize=(size_px * len(views) / dpi, size_px / dpi),
                             dpi=dpi, squeeze=False)
    colors = _garment_face_colors(garment)
    v = np.asarray(garment.vertices)
    for ax, view in zip(axes[0], views):
        _draw_mesh(ax, v, garment.faces, view, colors, linewidth=0.15)
        xy, _ = _project(v, view)
        _frame_axes(ax, xy, pad=0.2)
        ax.set_title(view, fontsize=9)
        if keypoints:
            for name, idx in garment.keypoints.items():
                p = xy[idx]
                ax.plot(p[0], p[1], "o", ms=5, mec="k", mfc="yellow", mew=0.8, zorder=5)
                ax.annotate(name, p, xytext=(3, 3), textcoords="offset points", fontsize=6,
                            zorder=6, color="k",
                            bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
    fig.suptitle(title if title is not None else
                 f"{garment.name} ({garment.category}) V={garment.num_vertices} F={garment.num_faces}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def render_grid(garments: Sequence, path, ncols: int = 4, cell_px: int = 220,
                view: str = "top", keypoints: bool = False, titles: Sequence[str] | None = None,
                same_scale: bool = True) -> str:
    """A grid of garments (one view each), shared metric scale by default. Returns path."""
    path = _check_out(path)
    if len(garments) == 0:
        raise ValueError("render_grid needs at least one garment")
    ncols = max(1, min(int(ncols), len(garments)))
    nrows = int(np.ceil(len(garments) / ncols))
    dpi = 100
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * cell_px / dpi, nrows * cell_px / dpi),
                             dpi=dpi, squeeze=False)
    spans = [np.ptp(_project(np.asarray(g.vertices), view)[0], axis=0).max() for g in garments]
    span = max(spans)
    for i, ax in enumerate(axes.ravel()):
        if i >= len(garments):
            ax.axis("off")
            continue
        g = garments[i]
        _draw_mesh(ax, g.vertices, g.faces, view, _garment_face_colors(g), linewidth=0.0)
        xy, _ = _project(np.asarray(g.vertices), view)
        if same_scale:
            c = 0.5 * (xy.min(0) + xy.max(0))
            r = 0.5 * span * 1.05
            ax.set_xlim(c[0] - r, c[0] + r)
            ax.set_ylim(c[1] - r, c[1] + r)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        else:
            _frame_axes(ax, xy)
        if keypoints:
            k = np.array(list(g.keypoints.values()))
            ax.plot(xy[k, 0], xy[k, 1], "o", ms=2.5, mfc="yellow", mec="k", mew=0.4)
        ax.set_title(titles[i] if titles is not None else g.name, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _fig_to_image(fig) -> Image.Image:
    fig.canvas.draw()
    buf = np.asarray(fig.canvas.buffer_rgba())
    return Image.fromarray(buf[..., :3].copy())


def _save_gif(images: list[Image.Image], path: str, fps: float) -> None:
    if not images:
        raise ValueError("no frames to write")
    pal = [im.convert("P", palette=Image.ADAPTIVE, colors=128) for im in images]
    pal[0].save(path, save_all=True, append_images=pal[1:], duration=int(round(1000 / fps)),
                loop=0, optimize=False)


def render_points_gif(frames, path, fps: float = 10.0, view: str = "oblique",
                      size_px: int = 400, max_points: int = 4096, point_size: float = 2.0,
                      titles: Sequence[str] | None = None, colors=None, seed: int = 0) -> str:
    """A GIF of point-cloud frames [T, N, 3] (fixed axes; colour = height or `colors`).

    Points beyond `max_points` are subsampled (the same subset in every frame).
    """
    path = _check_out(path)
    frames = np.asarray(frames, np.float64)
    if frames.ndim != 3 or frames.shape[-1] != 3:
        raise ValueError(f"frames must have shape [T, N, 3], got {frames.shape}")
    if not np.isfinite(frames).all():
        raise ValueError("frames contain NaN or inf")
    t, n, _ = frames.shape
    sel = np.arange(n)
    if n > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))
    frames = frames[:, sel]
    xy_all, _ = _project(frames.reshape(-1, 3), view)
    zmin, zmax = frames[..., 2].min(), frames[..., 2].max()
    dpi = 100
    fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    _frame_axes(ax, xy_all)
    c0 = None if colors is None else np.asarray(colors)[sel]
    xy0, _ = _project(frames[0], view)
    sc = ax.scatter(xy0[:, 0], xy0[:, 1], s=point_size, c=frames[0, :, 2] if c0 is None else c0,
                    cmap="viridis", vmin=zmin, vmax=max(zmax, zmin + 1e-6), linewidths=0)
    txt = ax.set_title("", fontsize=8)
    fig.tight_layout()
    images = []
    for i in range(t):
        xy, depth = _project(frames[i], view)
        order = np.argsort(depth)
        sc.set_offsets(xy[order])
        if c0 is None:
            sc.set_array(frames[i, order, 2])
        txt.set_text(titles[i] if titles is not None else f"frame {i}")
        images.append(_fig_to_image(fig))
    plt.close(fig)
    _save_gif(images, path, fps)
    return path


def render_mesh_gif(vertices, faces, path, fps: float = 10.0, view: str = "oblique",
                    size_px: int = 400, max_faces: int = 4000, layer=None,
                    titles: Sequence[str] | None = None, seed: int = 0, overlay=None) -> str:
    """A GIF of a mesh rollout: vertices [T, V, 3], faces [F, 3] (fixed axes).

    Meshes with more than `max_faces` faces draw a random subset of them. `layer` (int8
    [V], optional) colours back-panel faces orange. `overlay` (optional): a second mesh
    (vertices [T, Vo, 3], faces [Fo, 3]) drawn grey in the same depth order, e.g. the
    arms' link capsules (`mfjax.robot.capsule_mesh`); the axes then frame both.
    """
    path = _check_out(path)
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices must have shape [T, V, 3], got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {faces.shape}")
    if faces.min() < 0 or faces.max() >= vertices.shape[1]:
        raise ValueError("faces index vertices out of range")
    if not np.isfinite(vertices).all():
        raise ValueError("vertices contain NaN or inf")
    if len(faces) > max_faces:
        faces = faces[np.sort(np.random.default_rng(seed).choice(len(faces), max_faces, replace=False))]
    base = None
    if layer is not None:
        is_back = (np.asarray(layer)[faces] == 0).any(axis=1)
        base = np.where(is_back[:, None], _BACK[None], _FRONT[None])
    if overlay is not None:
        ov, of = np.asarray(overlay[0], np.float64), np.asarray(overlay[1], np.int64)
        if ov.ndim != 3 or ov.shape[0] != vertices.shape[0] or ov.shape[-1] != 3:
            raise ValueError(f"overlay vertices must have shape [{vertices.shape[0]}, Vo, 3], got {ov.shape}")
        if of.ndim != 2 or of.shape[1] != 3 or of.min() < 0 or of.max() >= ov.shape[1]:
            raise ValueError("overlay faces must be [Fo, 3] indices of the overlay vertices")
        if not np.isfinite(ov).all():
            raise ValueError("overlay vertices contain NaN or inf")
        base = np.concatenate([np.tile(_FRONT, (len(faces), 1)) if base is None else base,
                               np.tile(_OVERLAY, (len(of), 1))])
        faces = np.concatenate([faces, of + vertices.shape[1]])
        vertices = np.concatenate([vertices, ov], axis=1)
    xy_all, _ = _project(vertices.reshape(-1, 3), view)
    dpi = 100
    fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    _frame_axes(ax, xy_all)
    pc = PolyCollection([], linewidths=0)
    ax.add_collection(pc)
    txt = ax.set_title("", fontsize=8)
    fig.tight_layout()
    images = []
    for i in range(len(vertices)):
        polys, col = _shaded_faces(vertices[i], faces, view, base)
        pc.set_verts(polys)
        pc.set_facecolors(col)
        txt.set_text(titles[i] if titles is not None else f"frame {i}")
        images.append(_fig_to_image(fig))
    plt.close(fig)
    _save_gif(images, path, fps)
    return path


def render_contact_sheet(clouds: Sequence, path, titles: Sequence[str] | None = None,
                         ncols: int = 4, cell_px: int = 240, view: str = "oblique",
                         point_size: float = 1.5, colors: Sequence | None = None,
                         same_scale: bool = True) -> str:
    """Small multiples of point clouds (each [N, 3]); optional per-point `colors`."""
    path = _check_out(path)
    if len(clouds) == 0:
        raise ValueError("render_contact_sheet needs at least one point cloud")
    clouds = [np.asarray(c, np.float64) for c in clouds]
    for c in clouds:
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"each point cloud must have shape [N, 3], got {c.shape}")
    ncols = max(1, min(int(ncols), len(clouds)))
    nrows = int(np.ceil(len(clouds) / ncols))
    dpi = 100
    fig, axes = plt.subplots(nrows, ncols, figsize=(ncols * cell_px / dpi, nrows * cell_px / dpi),
                             dpi=dpi, squeeze=False)
    allxy = _project(np.concatenate(clouds), view)[0]
    for i, ax in enumerate(axes.ravel()):
        if i >= len(clouds):
            ax.axis("off")
            continue
        xy, depth = _project(clouds[i], view)
        order = np.argsort(depth)
        col = clouds[i][order, 2] if colors is None else np.asarray(colors[i])[order]
        ax.scatter(xy[order, 0], xy[order, 1], s=point_size, c=col, cmap="viridis", linewidths=0)
        _frame_axes(ax, allxy if same_scale else xy)
        if titles is not None:
            ax.set_title(titles[i], fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
