"""Depth rendering (vs brute-force ray casting), noise, observation, and from_rgbd (area of a
known rectangle, outliers, bad inputs, the shipped recording)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import metrics, perception
from mfjax.sim import grid_cloth

RECT_W, RECT_H, RECT_Z = 0.5, 0.3, 0.003


def _rectangle(z=RECT_Z, w=RECT_W, h=RECT_H, x0=0.0, y0=0.0, n=(26, 16)):
    v, f = grid_cloth(n[0], n[1], 1.0)
    v = np.asarray(v, np.float64)
    v = v / (v.max(axis=0) - v.min(axis=0) + 1e-12)  # unit square (z stays 0)
    v = v * np.array([w, h, 0.0]) + np.array([x0, y0, z])
    return v.astype(np.float32), np.asarray(f, np.int32)


@pytest.fixture(scope="module")
def cam():
    return perception.d435()


@pytest.fixture(scope="module")
def rect_render(cam):
    v, f = _rectangle()
    depth, mask, overflow = jax.jit(lambda v: perception.render_depth(cam, v, f, tile=16))(jnp.asarray(v))
    noisy = perception.add_depth_noise(jax.random.PRNGKey(0), depth)
    return v, f, np.asarray(depth), np.asarray(noisy), np.asarray(mask), bool(overflow)


def _ray_cast(cam, v, f):
    """Brute force: per pixel, the nearest triangle hit along its ray (camera frame)."""
    rays = np.asarray(perception.pixel_rays(cam)).reshape(-1, 3)
    pc = np.asarray(perception.to_camera(cam, jnp.asarray(v)))
    best = np.full(rays.shape[0], np.inf)
    for a, b, c in pc[f]:
        e1, e2 = b - a, c - a
        p = np.cross(rays, e2)
        det = p @ e1
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = -a
        u = (p @ s) * inv
        q = np.cross(s, e1)
        w = (rays @ q) * inv
        t = (q @ e2) * inv  # ray = t * (x, y, 1): t is the depth
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    return best.reshape(cam.height, cam.width)


def test_render_matches_ray_casting():
    small = perception.d435(height=0.8, width=80, image_height=60)
    rng = np.random.default_rng(0)
    centres = rng.uniform([-0.2, -0.15, 0.0], [0.2, 0.15, 0.2], (12, 3))
    v = (centres[:, None, :] + rng.uniform(-0.15, 0.15, (12, 3, 3))).reshape(-1, 3).astype(np.float32)
    f = np.arange(36, dtype=np.int32).reshape(12, 3)
    tile = perception.tile_for(small, v, f)
    render = jax.jit(lambda v, tile: perception.render_depth(small, v, jnp.asarray(f), tile=tile,
                                                            table_height=None), static_argnums=1)
    depth, mask, overflow = render(jnp.asarray(v), tile)
    ref = _ray_cast(small, v, f)
    assert not bool(overflow)
    hit = np.isfinite(ref)
    # Pixels whose centre lies on a triangle edge may differ; they are few.
    agree = (np.asarray(mask) == hit).mean()
    assert agree > 0.99 and hit.sum() > 300
    both = hit & np.asarray(mask)
    np.testing.assert_allclose(np.asarray(depth)[both], ref[both], atol=1e-4)
    # A tile smaller than the triangles is reported, not silently cut.
    assert bool(render(jnp.asarray(v), 3)[2])


def test_render_rectangle_and_table(cam, rect_render):
    v, f, depth, _, mask, overflow = rect_render
    assert not overflow
    pts = np.asarray(perception.backproject(cam, jnp.asarray(depth)))
    np.testing.assert_allclose(pts[mask][:, 2], RECT_Z, atol=1e-4)
    assert (np.abs(pts[mask][:, 0]) <= RECT_W / 2 + 1e-3).all()
    np.testing.assert_allclose(pts[~mask][:, 2], 0.0, atol=1e-4)  # the table
    # Pixel footprint x count = area (within the boundary pixels' share).
    px = (1.1 - RECT_Z) / float(cam.fx)
    assert abs(mask.sum() * px * px / (RECT_W * RECT_H) - 1) < 0.01


def test_depth_noise_model(rect_render):
    _, _, depth, noisy, mask, _ = rect_render
    err = (noisy - depth)[mask]
    sigma = 0.001 + 0.0019 * (1.1 - RECT_Z - 0.4) ** 2
    assert abs(err.std() / sigma - 1) < 0.03
    assert abs(err.mean()) < 0.1 * sigma


def test_from_rgbd_recovers_rectangle_area(cam, rect_render):
    _, _, _, noisy, mask, _ = rect_render
    u16 = perception.to_uint16_mm(noisy)
    pts = perception.from_rgbd(u16, mask, cam.intrinsics(), np.asarray(cam.cam_to_table))
    assert pts.shape == (2048, 3) and pts.dtype == np.float32
    area = metrics.covered_area(pts)
    assert abs(area / (RECT_W * RECT_H) - 1) < 0.02, area
    # Float metres, a 0/255 mask and a 3x3 matrix give the same surface (the voxels of
    # float32 metres can round differently, so compare geometry); same seed, same bytes.
    pts_f = perception.from_rgbd(u16.astype(np.float32) / 1000, mask.astype(np.uint8) * 255,
                                 cam.matrix(), np.asarray(cam.cam_to_table))
    from scipy.spatial import cKDTree

    assert cKDTree(pts).query(pts_f)[0].max() < 0.01
    assert abs(metrics.covered_area(pts_f) / area - 1) < 0.01
    np.testing.assert_array_equal(pts, perception.from_rgbd(u16, mask, cam.intrinsics(),
                                                            np.asarray(cam.cam_to_table)))


def test_from_rgbd_removes_flying_pixels(cam, rect_render):
    _, _, _, noisy, mask, _ = rect_render
    u16 = perception.to_uint16_mm(noisy)
    rng = np.random.default_rng(1)
    vv, uu = np.nonzero(mask)
    pick = rng.choice(vv.size, 60, replace=False)
    u16[vv[pick], uu[pick]] = rng.integers(400, 900, 60)  # spikes 0.2-0.7 m above the table
    pts = perception.from_rgbd(u16, mask, cam.intrinsics(), np.asarray(cam.cam_to_table))
    assert pts[:, 2].max() < 0.02


def test_from_rgbd_rejects_bad_inputs(cam, rect_render):
    _, _, _, noisy, mask, _ = rect_render
    u16 = perception.to_uint16_mm(noisy)
    k, t = cam.intrinsics(), np.asarray(cam.cam_to_table)
    cases = [
        ((u16, mask[:-1], k, t), "does not match depth shape"),
        ((u16, np.zeros_like(mask), k, t), "mask is empty"),
        ((np.zeros_like(u16), mask, k, t), "all zero"),
        ((u16[None], mask, k, t), "2-D"),
        ((np.where(mask, 0, u16).astype(np.uint16), mask, k, t), "no depth reading"),
        ((u16.astype(np.float32), mask, k, t), "metres"),
        ((u16, mask, {"fx": 615.0}, t), "intrinsics lack"),
        ((u16, mask, k, np.eye(3)), "4x4"),
        ((u16, mask, k, t * 2.0), "rigid"),
    ]
    for args, msg in cases:
        with pytest.raises(ValueError, match=msg):
            perception.from_rgbd(*args)
    tiny = np.zeros_like(mask)
    tiny[240, 320:330] = True
    with pytest.raises(ValueError, match="too few|only"):
        perception.from_rgbd(u16, tiny, k, t)


def test_observe_sees_only_the_top(cam):
    # A small sheet 5 cm above a big one: where they overlap the camera sees the top one.
    v0, f0 = _rectangle()
    v1, f1 = _rectangle(z=0.05, w=0.2, h=0.1, x0=0.05, y0=0.02, n=(11, 6))
    v = np.concatenate([v0, v1])
    f = np.concatenate([f0, f1 + v0.shape[0]])
    obs = jax.jit(lambda v, k: perception.observe(cam, v, f, k, tile=16))
    pts, count, overflow = obs(jnp.asarray(v), jax.random.PRNGKey(2))
    pts = np.asarray(pts)
    assert not bool(overflow) and pts.shape == (2048, 3) and int(count) > 2048
    under = (np.abs(pts[:, 0] - 0.05) < 0.09) & (np.abs(pts[:, 1] - 0.02) < 0.04)
    assert under.sum() > 100
    np.testing.assert_allclose(pts[under, 2], 0.05, atol=0.01)
    assert (np.abs(pts[~under, 2] - RECT_Z) < 0.01).mean() > 0.9
    # Uniform over the visible garment: the area ratio matches the pixel ratio.
    assert abs(metrics.covered_area(pts) / (RECT_W * RECT_H) - 1) < 0.04


def test_recorded_example():
    rec = perception.load_recording(perception.RECORDING_DIR)
    assert rec["depth"].dtype == np.uint16 and rec["depth"].shape == (480, 640)
    pts = perception.from_rgbd(rec["depth"], rec["mask"], rec["intrinsics"], rec["extrinsics"])
    v = rec["vertices"]
    from scipy.spatial import cKDTree

    # Every point lies on the garment, and the points cover all of it (top-down).
    d_pts, _ = cKDTree(v[:, :2]).query(pts[:, :2])
    f = rec["faces"]
    spacing = np.median(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1))
    assert d_pts.max() < 1.5 * spacing
    d_v, _ = cKDTree(pts[:, :2]).query(v[:, :2])
    assert np.quantile(d_v, 0.99) < 0.02
    assert (np.abs(pts[:, 2] - v[:, 2].mean()) < 0.02).all()
