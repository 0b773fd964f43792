"""Tests of mfjax.render: files written, right sizes, drawn where the garment is."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mfjax import render
from mfjax.garments import sample_garments


@pytest.fixture(scope="module")
def garments():
    return (sample_garments(0, "short-sleeve", 2, resolution=400)
            + sample_garments(0, "pants", 2, resolution=400))


def _is_white(px):
    return np.all(np.asarray(px)[:3] > 245)


def test_render_garment_png(tmp_path, garments):
    g = garments[0]
    p = render.render_garment(g, tmp_path / "sub" / "g.png", views=("top", "oblique"), size_px=300)
    im = Image.open(p)
    assert im.size == (600, 300)
    a = np.asarray(im.convert("RGB")).astype(float)
    assert a.std() > 10  # not blank
    # Garment drawn in the middle of the top view, background at the corner.
    assert not _is_white(a[150, 150]) and _is_white(a[5, 5])
    # Keypoint markers (yellow) are present.
    yellow = (a[..., 0] > 200) & (a[..., 1] > 200) & (a[..., 2] < 80)
    assert yellow.sum() > 20
    p1 = render.render_garment(g, tmp_path / "one.png", views=("top",), size_px=200,
                               keypoints=False)
    im1 = np.asarray(Image.open(p1).convert("RGB"))
    assert im1.shape[:2] == (200, 200)
    assert not ((im1[..., 0] > 200) & (im1[..., 1] > 200) & (im1[..., 2] < 80)).any()
    with pytest.raises(ValueError, match="unknown view"):
        render.render_garment(g, tmp_path / "bad.png", views=("sideways",))


def test_render_grid_png(tmp_path, garments):
    p = render.render_grid(garments, tmp_path / "grid.png", ncols=2, cell_px=150)
    im = Image.open(p)
    assert im.size == (300, 300)
    with pytest.raises(ValueError, match="at least one"):
        render.render_grid([], tmp_path / "empty.png")


def test_render_points_gif(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.3, 0.3, (3000, 3)) * np.array([1, 1, 0.01])
    frames = np.stack([base + np.array([0, 0, 0.02 * t]) for t in range(6)])
    p = render.render_points_gif(frames, tmp_path / "pts.gif", size_px=160, max_points=1000)
    im = Image.open(p)
    assert im.size == (160, 160) and im.n_frames == 6
    # Frames differ (the cloud rises).
    im.seek(0)
    f0 = np.asarray(im.convert("RGB")).copy()
    im.seek(5)
    f5 = np.asarray(im.convert("RGB"))
    assert np.abs(f0.astype(int) - f5.astype(int)).sum() > 0
    with pytest.raises(ValueError, match=r"\[T, N, 3\]"):
        render.render_points_gif(base, tmp_path / "bad.gif")
    bad = frames.copy()
    bad[2, 5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        render.render_points_gif(bad, tmp_path / "bad.gif")


def test_render_mesh_gif(tmp_path, garments):
    g = garments[0]
    v = np.stack([g.vertices + np.array([0, 0, 0.05 * np.sin(t)], np.float32) for t in range(4)])
    p = render.render_mesh_gif(v, g.faces, tmp_path / "mesh.gif", size_px=180, layer=g.layer)
    im = Image.open(p)
    assert im.size == (180, 180) and im.n_frames == 4
    with pytest.raises(ValueError, match="out of range"):
        render.render_mesh_gif(v, g.faces + g.num_vertices, tmp_path / "bad.gif")


def test_render_contact_sheet(tmp_path, garments):
    clouds = [g.vertices for g in garments[:3]]
    p = render.render_contact_sheet(clouds, tmp_path / "sheet.png", titles=["a", "b", "c"],
                                    ncols=3, cell_px=120)
    assert Image.open(p).size == (360, 120)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        render.render_contact_sheet([np.zeros((5, 2))], tmp_path / "bad.png")
