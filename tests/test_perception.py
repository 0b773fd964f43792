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


# --------------------------------------------------------------------------- the arms in view

def _ray_segment_first_hit(rays, a, b, r):
    """Brute force, NumPy: the first distance t along unit rays [R, 3] from the origin
    at which the distance to segment a-b drops to r (convex in t: ternary search for
    its minimum, then bisection on the near side); inf where it stays above r."""
    def dist(t):
        p = rays * t[:, None]
        ab = b - a
        s = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)

    lo, hi = np.zeros(len(rays)), np.full(len(rays), 3.0)
    for _ in range(80):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        closer = dist(m1) < dist(m2)
        hi, lo = np.where(closer, m2, hi), np.where(closer, lo, m1)
    tmin = 0.5 * (lo + hi)
    hit = dist(tmin) < r
    lo, hi = np.zeros(len(rays)), tmin.copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        inside = dist(mid) < r
        hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
    return np.where(hit, hi, np.inf)


def test_render_capsules_matches_brute_force():
    small = perception.d435(height=0.8, width=80, image_height=60)
    p0 = np.array([[-0.2, -0.1, 0.3], [0.05, 0.0, 0.1], [0.1, 0.12, 0.45]], np.float32)
    p1 = np.array([[0.15, 0.05, 0.25], [0.05, 0.0, 0.4], [0.3, 0.05, 0.45]], np.float32)
    rad = np.array([0.04, 0.05, 0.03], np.float32)
    depth = np.asarray(jax.jit(lambda a, b, r: perception.render_capsules(small, a, b, r))(p0, p1, rad))
    rays = np.asarray(perception.pixel_rays(small)).reshape(-1, 3)
    norm = np.linalg.norm(rays, axis=1)
    rot, t = np.asarray(small.cam_to_table[:3, :3]), np.asarray(small.cam_to_table[:3, 3])
    a, b = (p0 - t) @ rot, (p1 - t) @ rot   # camera frame
    ref = np.min([_ray_segment_first_hit(rays / norm[:, None], a[i], b[i], rad[i])
                  for i in range(3)], axis=0) / norm
    ref = ref.reshape(small.height, small.width)
    hit = np.isfinite(ref)
    assert hit.sum() > 300 and (~hit).sum() > 300
    assert ((depth < perception.FAR) == hit).mean() > 0.995
    both = hit & (depth < perception.FAR)
    np.testing.assert_allclose(depth[both], ref[both], atol=5e-4)


def test_observe_hides_the_garment_under_the_arm(cam):
    # A capsule (a link) between the camera and a flat rectangle: the camera sees it, and
    # no observed garment point lies behind it.
    cam = perception.d435(width=320, image_height=240)  # (half resolution: cheaper)
    v, f = _rectangle()
    caps = (np.array([[-0.2, -0.1, 0.3]], np.float32), np.array([[0.15, 0.05, 0.25]], np.float32),
            np.array([0.05], np.float32))
    obs = jax.jit(lambda v, k, occ: perception.observe(cam, v, f, k, tile=16, noise=False,
                                                       num_points=1024, occluders=occ))
    key = jax.random.PRNGKey(3)
    free, count_free, _ = obs(jnp.asarray(v), key, None)
    seen, count_seen, _ = obs(jnp.asarray(v), key, caps)

    def behind(pts):  # the camera's line of sight to each point passes through the capsule
        c = np.asarray(cam.cam_to_table[:3, 3])
        s = np.linspace(0.0, 1.0, 400)[None, :, None]
        line = c + s * (np.asarray(pts)[:, None, :] - c)           # [P, 400, 3]
        a, b, r = caps[0][0], caps[1][0], caps[2][0]
        u = np.clip(((line - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        d = np.linalg.norm(line - (a + u[..., None] * (b - a)), axis=-1)
        return d.min(axis=1) < r - 1e-3

    assert behind(free).sum() > 50             # the capsule covers part of the garment
    assert not behind(seen).any()
    # The mask loses the garment pixels the capsule hides (up to rays grazing its
    # silhouette, rounded differently outside jit).
    depth, mask, _ = perception.render_depth(cam, jnp.asarray(v), jnp.asarray(f), tile=16)
    arm = np.asarray(perception.render_capsules(cam, *caps))
    hidden = int((np.asarray(mask) & (arm <= np.asarray(depth))).sum())
    assert hidden > 1000 // 4 and abs(int(count_free) - int(count_seen) - hidden) <= 0.002 * hidden


# --------------------------------------------------------------------------- the camera on points

def _mesh_visible(cam, v, f, tol=0.002):
    """Vertices the mesh renderer sees: not behind the rendered surface at their pixel."""
    tile = perception.tile_for(cam, v, f)
    depth, _, _ = perception.render_depth(cam, jnp.asarray(v), jnp.asarray(f), tile=tile,
                                          table_height=None)
    uv, z = perception.project(cam, jnp.asarray(v))
    uv = np.rint(np.asarray(uv)).astype(int)
    d = np.asarray(depth)[np.clip(uv[:, 1], 0, cam.height - 1), np.clip(uv[:, 0], 0, cam.width - 1)]
    return np.asarray(z) <= d + tol


def _paper_fold(x, crease_x, gap=0.012):
    """The part left of x = crease_x turned over onto the rest (layers `gap` apart)."""
    x = x.copy()
    top = x[:, 2].max()
    m = x[:, 0] < crease_x
    x[m, 0] = 2 * crease_x - x[m, 0]
    x[m, 2] = top + gap + (top - x[m, 2])
    return x


@pytest.fixture(scope="module")
def tshirt_views():
    """A simulated flat T-shirt (layers separated by the simulator) and a fold of it,
    sampled like the dataset (2048 vertex ids, with replacement), with the mesh
    camera's visibility of every sampled point."""
    from mfjax import sim
    from mfjax.folding.program import SEPARATE_ITERATIONS
    from mfjax.garments import sample_garments

    g = sample_garments(3, "short-sleeve", 1, resolution=1000)[0]
    model = sim.build_model(np.asarray(g.vertices), np.asarray(g.faces), sim.SimParams())
    flat = np.asarray(sim.init(model, separate_iterations=SEPARATE_ITERATIONS).positions)
    ids = np.sort(np.random.default_rng(0).choice(len(flat), 2048, replace=True))
    cam = perception.d435()
    out = {}
    for name, x in (("flat", flat), ("folded", _paper_fold(flat, -0.05))):
        out[name] = (x[ids], _mesh_visible(cam, x, np.asarray(g.faces))[ids])
    return out, np.asarray(g.layer)[ids], flat[ids]


def test_visible_points_match_the_mesh_camera(cam, tshirt_views):
    views, layer, flat = tshirt_views
    vis = jax.jit(lambda p: perception.visible_points(cam, p))
    for name, (pts, ref) in views.items():
        ours = np.asarray(vis(jnp.asarray(pts)))
        # Measured: 99.7 % (flat) and 93 % (folded) of the points agree with the
        # renderer; a kept point is a visible one (precision 99.8 % / 99.3 %). The fold
        # loses recall (81 %): a strip about one point spacing wide beside the flap's
        # edge counts as covered, so the flap is over-represented in the kept cloud
        # (72 % of it against the camera's 58 %).
        assert np.mean(ours == ref) > (0.97 if name == "flat" else 0.9), name
        assert np.mean(ref[ours]) > 0.97, name
        assert np.mean(ours[ref]) > (0.97 if name == "flat" else 0.75), name
        if name == "flat":  # what the camera sees is the front layer (and the seams)
            assert abs(np.mean(layer[ours] == 1) - np.mean(layer[ref] == 1)) < 0.02
            assert np.mean(layer[ours] == 0) < 0.03
        else:  # the turned-over flap shows its back layer; the covered part is hidden
            flap = flat[:, 0] < -0.05
            top = flap & (layer == 0)
            assert 0.0 <= np.mean(top[ours]) - np.mean(top[ref]) < 0.2
            assert not (flap & (layer == 1))[ours].any()   # the flap's underside
            covered = ~flap & (pts[:, 0] < 0.05) & (layer != 2)
            assert covered.sum() > 100 and not ours[covered].any()


def test_camera_view_keeps_each_point_with_its_future(cam, tshirt_views):
    from mfjax.training import camera_aug

    views, _, _ = tshirt_views
    pts, _ = views["folded"]
    rng = np.random.default_rng(1)
    steps = np.linspace(0, 1, 21)[:, None, None]
    traj = (pts[None] + steps * rng.normal(0, 0.05, pts.shape)).astype(np.float32)  # [21, N, 3]
    out, src, vis = jax.jit(camera_aug.camera_view)(jnp.asarray(traj), jax.random.PRNGKey(4))
    out, src, vis = np.asarray(out), np.asarray(src), np.asarray(vis)
    np.testing.assert_array_equal(vis, np.asarray(perception.visible_points(cam, jnp.asarray(pts))))
    assert vis[src].all() and (src[vis] == np.nonzero(vis)[0]).all()
    assert len(np.unique(src)) > 0.9 * vis.sum()      # hidden slots spread over the visible
    np.testing.assert_array_equal(out[1:], traj[1:, src])   # the same points' futures
    # The observation moved along each point's pixel ray by the D435 depth noise.
    c = np.asarray(cam.cam_to_table[:3, 3])
    a, b = traj[0, src] - c, out[0] - c
    assert np.abs(np.cross(a, b)).max() / np.linalg.norm(a, axis=1).min() < 1e-5
    dz = (c[2] - out[0, :, 2]) - (c[2] - traj[0, src, 2])
    sigma = np.asarray(perception.depth_noise_sigma(jnp.asarray(c[2] - traj[0, src, 2])))
    assert 0.9 < np.std(dz / sigma) < 1.1 and np.abs(dz / sigma).max() < 5.5
    # With a probability; and as the CVAE's augmentation (a switch, off by default).
    key = jax.random.PRNGKey(5)
    np.testing.assert_array_equal(camera_aug.camera_augment(jnp.asarray(traj), key, 0.0), traj)
    k_view = jax.random.split(key)[1]
    np.testing.assert_array_equal(camera_aug.camera_augment(jnp.asarray(traj), key, 1.0),
                                  camera_aug.camera_view(jnp.asarray(traj), k_view)[0])
    from mfjax.training import cvae
    off = dict(start_frame_prob=0.0, occlusion_prob=0.0, rotation_deg=0.0, height_scale=(1.0, 1.0))
    assert cvae.TrainConfig().camera_prob == 0.0
    tc = cvae.TrainConfig(camera_prob=1.0, **off)
    assert cvae.TrainConfig.from_dict(tc.to_dict()) == tc
    np.testing.assert_array_equal(cvae.augment(jnp.asarray(traj), key, tc),
                                  camera_aug.camera_augment(jnp.asarray(traj), jax.random.fold_in(key, 8), 1.0))
    np.testing.assert_array_equal(cvae.augment(jnp.asarray(traj), key, cvae.TrainConfig(**off)), traj)
