"""Fold metrics against analytic shapes: areas, rectangularity, area ratio, IoU, success."""

import functools

import numpy as np
import pytest

from mfjax import metrics as M

SIDE = 0.48  # metres: shapes are garment-sized


def _polygon_boundary(verts, g):
    out = []
    for a, b in zip(verts, np.roll(verts, -1, axis=0)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / g)))
        out.append(a + (b - a) * (np.arange(n) / n)[:, None])
    return np.concatenate(out)


def _inside(name, x):
    h = SIDE / 2
    box = (np.abs(x[:, 0]) <= h + 1e-12) & (np.abs(x[:, 1]) <= h + 1e-12)
    if name == "square":
        return box
    if name == "L":
        return box & ~((x[:, 0] > 1e-12) & (x[:, 1] > 1e-12))
    return (x ** 2).sum(1) <= h * h * (1 - 1e-12)


def _boundary(name, g):
    h = SIDE / 2
    if name == "square":
        return _polygon_boundary(np.array([[-h, -h], [h, -h], [h, h], [-h, h]]), g)
    if name == "L":
        return _polygon_boundary(np.array([[-h, -h], [h, -h], [h, 0], [0, 0], [0, h], [-h, h]]), g)
    n = int(np.ceil(2 * np.pi * h / g))
    t = np.arange(n) / n * 2 * np.pi
    return h * np.stack([np.cos(t), np.sin(t)], axis=1)


TRUE_AREA = {"square": SIDE ** 2, "L": 0.75 * SIDE ** 2, "disc": np.pi * SIDE ** 2 / 4}
TRUE_RECT = {"square": 1.0, "L": 0.75, "disc": np.pi / 4}


@functools.lru_cache(maxsize=None)
def mesh_points(name, n, seed=0):
    """n points sampled from the vertices of a grid mesh of the shape with ~2n vertices
    (interior lattice + vertices along the boundary), as the dataset samples a garment."""
    g = np.sqrt(TRUE_AREA[name] / (2 * n))
    xs = np.arange(-SIDE / 2, SIDE / 2 + 1e-9, g)
    X, Y = np.meshgrid(xs, xs)
    p = np.stack([X.ravel(), Y.ravel()], axis=1)
    v = np.unique(np.round(np.concatenate([p[_inside(name, p)], _boundary(name, g)]), 12), axis=0)
    rng = np.random.default_rng(seed)
    return v[rng.choice(v.shape[0], n, replace=False)]


@functools.lru_cache(maxsize=None)
def uniform_points(name, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(o) for o in out) < n:
        x = rng.uniform(-SIDE / 2, SIDE / 2, (3 * n, 2))
        out.append(x[_inside(name, x)])
    return np.concatenate(out)[:n]


def rotate(p, theta, centre=(0.0, 0.0)):
    c, s = np.cos(theta), np.sin(theta)
    q = np.asarray(p)[:, :2] - centre
    return q @ np.array([[c, -s], [s, c]]).T + centre


@functools.lru_cache(maxsize=None)
def measured(model, name, n, theta):
    p = (mesh_points if model == "mesh" else uniform_points)(name, n)
    m = M.occupancy_mask(rotate(p, theta, centre=(0.03, -0.02)))
    return m.area, M.mask_rectangularity(m)


SHAPES = ("square", "L", "disc")
ANGLES = (0.0, 0.4, np.pi / 4)


@pytest.mark.parametrize("name", SHAPES)
def test_rectangularity_of_analytic_shapes(name):
    for theta in ANGLES:
        _, rect = measured("mesh", name, 2048, theta)
        assert rect == pytest.approx(TRUE_RECT[name], rel=0.01), (name, theta)
        _, rect = measured("uniform", name, 2048, theta)
        assert rect == pytest.approx(TRUE_RECT[name], rel=0.025), (name, theta)


@pytest.mark.parametrize("model", ("mesh", "uniform"))
@pytest.mark.parametrize("name", SHAPES)
def test_density_and_rotation_independence(model, name):
    a_ref, r_ref = measured(model, name, 20000, 0.0)
    assert a_ref == pytest.approx(TRUE_AREA[name], rel=0.01)
    for theta in ANGLES:
        a, r = measured(model, name, 2048, theta)
        assert a == pytest.approx(a_ref, rel=0.02), ("density", theta)
        assert r == pytest.approx(r_ref, rel=0.02), ("density", theta)
        assert a == pytest.approx(TRUE_AREA[name], rel=0.025)
        a0, r0 = measured(model, name, 2048, 0.0)
        assert a == pytest.approx(a0, rel=0.02) and r == pytest.approx(r0, rel=0.02), ("rotation", theta)


def _fold_in_half(p3, layer_gap=0.004):
    f = p3.copy()
    left = f[:, 0] < 0
    f[left, 0] *= -1
    f[left, 2] += layer_gap
    return f


def test_fold_in_half_area_ratio():
    # A two-layer sheet (front and back at the same x, y, as a garment mesh projects) of
    # 0.6 x 0.4 m, folded left onto right about x = 0.
    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.2, 0.2, 41))
    sheet = np.stack([xs.ravel(), ys.ravel()], axis=1)
    verts = np.concatenate([np.c_[sheet, np.full(len(sheet), 0.004)], np.c_[sheet, np.full(len(sheet), 0.001)]])
    p = verts[rng.choice(len(verts), 2048, replace=False)]
    assert M.covered_area(p) == pytest.approx(0.24, rel=0.02)
    ratio = M.area_ratio(p, _fold_in_half(p))
    assert ratio == pytest.approx(0.5, rel=0.02)
    u = np.c_[rng.uniform(-0.3, 0.3, 4000), rng.uniform(-0.2, 0.2, 4000), np.zeros(4000)]
    assert M.area_ratio(u, _fold_in_half(u)) == pytest.approx(0.5, rel=0.02)


def test_iou_analytic():
    p = mesh_points("square", 2048)
    assert M.iou(p, p) == 1.0
    for d in (0.05, 0.12, 0.24):
        exact = (SIDE - d) / (SIDE + d)
        assert M.iou(p, p + [d, 0.0]) == pytest.approx(exact, rel=0.02), d
    assert M.iou(p, p + [SIDE + 0.05, 0.0]) == 0.0
    # Same shape, different densities and samplings: nearly the same region.
    assert M.iou(mesh_points("disc", 2048), uniform_points("disc", 6000)) > 0.97
    d = 0.1  # a disc and itself shifted: lens area / (2 disc - lens)
    r = SIDE / 2
    lens = 2 * r * r * np.arccos(d / (2 * r)) - d / 2 * np.sqrt(4 * r * r - d * d)
    q = mesh_points("disc", 2048)
    assert M.iou(q, q + [0.0, d]) == pytest.approx(lens / (2 * np.pi * r * r - lens), rel=0.02)


def test_raster_matches_point_location():
    # The scanline raster (cell centres inside kept triangles) against qhull's own point
    # location of every cell centre in the same triangulation.
    from scipy.spatial import Delaunay
    q = M._as_points2d(rotate(uniform_points("L", 400), 0.3))
    r = M._neighbour_radius(q)
    kept = M._alpha_triangles(q, r)
    h = M.point_spacing(q) / 8
    mask, off = M._rasterize(q, kept, h, pad=2)
    ij = np.stack(np.meshgrid(np.arange(mask.shape[0]), np.arange(mask.shape[1]), indexing="ij"), -1)
    centres = (ij.reshape(-1, 2) + np.asarray(off) + 0.5) * h
    tri = Delaunay(q)
    n = q.shape[0]

    def key(t):
        t = np.sort(t, axis=1).astype(np.int64)
        return (t[:, 0] * n + t[:, 1]) * n + t[:, 2]

    loc = tri.find_simplex(centres)
    kept_simplex = np.isin(key(tri.simplices), key(kept))
    ref = ((loc >= 0) & kept_simplex[np.maximum(loc, 0)]).reshape(mask.shape)
    assert ref.sum() > 1000
    assert np.count_nonzero(ref != mask) <= 0.001 * ref.sum()


def test_min_area_rectangle_vs_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=(40, 2)) * rng.uniform(0.2, 2.0, size=2)
        area, angle, w, h = M.min_area_rectangle(q)
        th = np.linspace(0, np.pi / 2, 20001)
        u = q @ np.stack([np.cos(th), np.sin(th)])
        v = q @ np.stack([-np.sin(th), np.cos(th)])
        brute = (np.ptp(u, axis=0) * np.ptp(v, axis=0)).min()
        assert area <= brute + 1e-12 and area >= brute * (1 - 1e-4)
        assert w * h == pytest.approx(area)
    # Growing by g: a unit square becomes (1 + 2g)^2.
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert M.min_area_rectangle(sq, grow=0.1)[0] == pytest.approx(1.44)


def test_robust_to_outliers_duplicates_and_order():
    p = mesh_points("square", 2048)
    a = M.covered_area(p)
    with_outlier = np.concatenate([p, [[2.0, 2.0]]])
    assert M.covered_area(with_outlier) == pytest.approx(a, rel=1e-9)
    doubled = np.concatenate([np.c_[p, np.zeros(len(p))], np.c_[p, np.full(len(p), 0.01)]])
    assert M.covered_area(doubled) == pytest.approx(a, rel=1e-9)
    perm = np.random.default_rng(0).permutation(len(p))
    assert M.covered_area(p[perm]) == pytest.approx(a, rel=1e-9)
    assert M.covered_area(p) == a  # deterministic
    # A sparse single layer beside a stack 6x denser stays filled (local scale).
    rng = np.random.default_rng(2)
    mix = np.concatenate([rng.uniform([-0.3, -0.2], [0, 0.2], (400, 2)),
                          rng.uniform([0, -0.2], [0.3, 0.2], (2400, 2))])
    assert M.covered_area(mix) == pytest.approx(0.24, rel=0.03)


def test_success_and_thresholds():
    rng = np.random.default_rng(4)
    xs, ys = np.meshgrid(np.linspace(-0.25, 0.25, 51), np.linspace(-0.35, 0.35, 71))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    flat = v[rng.choice(len(v), 2048, replace=False)]
    bottom_up = flat.copy()
    low = bottom_up[:, 1] < 0
    bottom_up[low, 1] *= -1
    bottom_up[low, 2] += 0.004
    assert M.success("no-sleeve", flat, bottom_up)
    assert not M.success("no-sleeve", flat, flat)                      # nothing folded
    # Folded to a quarter by a diagonal-ish crumple: small but a triangle -> not neat.
    tri = flat[(flat[:, 0] + 0.25) / 0.5 + (flat[:, 1] + 0.35) / 0.7 <= 1.0]
    assert M.rectangularity(tri) == pytest.approx(0.5, abs=0.03)
    assert not M.success("no-sleeve", flat, tri)
    # Pants: one fold in half (0.5) is not enough, two folds (0.25) are.
    assert not M.success("pants", flat, bottom_up)
    quarter = _fold_in_half(bottom_up)
    res = M.fold_metrics("pants", flat, quarter, oracle_final_points=quarter)
    assert res["success"] and res["area_ratio"] == pytest.approx(0.25, rel=0.03)
    assert res["iou"] == 1.0 and res["thresholds"] == M.SUCCESS_THRESHOLDS["pants"]
    rates = M.success_rates(["pants", "pants", "no-sleeve"], [True, False, True])
    assert rates["overall"] == {"rate": pytest.approx(2 / 3), "n": 3}
    assert rates["per_category"]["pants"]["rate"] == 0.5
    assert rates["per_category"]["pants"]["thresholds"] == M.SUCCESS_THRESHOLDS["pants"]
    assert "SUCCESS_THRESHOLDS" in rates["criterion"]
    with pytest.raises(ValueError, match="unknown category 'skirt'"):
        M.success("skirt", flat, bottom_up)


@pytest.mark.parametrize("bad, message", [
    (np.full((50, 3), np.nan), "NaN or inf"),
    (np.zeros((50, 4)), r"shape \[N, 3\] or \[N, 2\]"),
    (np.zeros(30), r"shape \[N, 3\] or \[N, 2\]"),
    (np.random.default_rng(0).normal(size=(5, 3)), "too few distinct points"),
    (np.zeros((50, 2)), "too few distinct points"),
    (np.c_[np.linspace(0, 1, 50), np.linspace(0, 2, 50)], "degenerate|no covered region"),
    (np.array([["a", "b"]] * 20), "numeric"),
])
def test_bad_input_is_rejected(bad, message):
    with pytest.raises(ValueError, match=message):
        M.covered_area(bad)
    with pytest.raises(ValueError, match=message):
        M.area_ratio(mesh_points("square", 2048), bad)


def _reflect(p, axis, line, side, gap=0.006):
    q = p.copy()
    m = side * (q[:, axis] - line) > 0
    q[m, axis] = 2 * line - q[m, axis]
    q[m, 2] += gap
    return q


def test_thresholds_separate_ideal_and_incomplete_folds_of_procedural_garments():
    # Exact geometric folds of real procedural garments (see the table at
    # SUCCESS_THRESHOLDS): the ideal fold passes, the flat garment and an incomplete fold
    # fail.
    from mfjax.garments import sample_garments

    rng = np.random.default_rng(0)
    for cat in ("no-sleeve", "short-sleeve", "pants"):
        for g in sample_garments(7, cat, 2):
            v = g.vertices.astype(np.float64)
            kp = g.keypoints
            p = v[rng.choice(len(v), 2048, replace=len(v) < 2048)]
            ymid = (v[:, 1].min() + v[:, 1].max()) / 2
            if cat == "short-sleeve":
                xl, xr = v[kp["left_armpit"], 0], v[kp["right_armpit"], 0]
                w = xr - xl
                ymid = (v[kp["hem_middle"], 1] + v[kp["neck"], 1]) / 2
                incomplete = _reflect(p, 1, ymid, -1)
                ideal = _reflect(_reflect(_reflect(p, 0, xl + w / 4, -1), 0, xr - w / 4, +1), 1, ymid, -1)
            elif cat == "pants":
                incomplete = _reflect(p, 0, 0.0, -1)
                ideal = _reflect(incomplete, 1, ymid, -1)
            else:
                ideal = _reflect(p, 1, ymid, -1)
                incomplete = _reflect(p, 1, v[:, 1].min() + (v[:, 1].max() - v[:, 1].min()) / 4, -1)
            assert M.success(cat, p, ideal), (cat, g.name, M.fold_metrics(cat, p, ideal))
            assert not M.success(cat, p, incomplete), (cat, g.name, M.fold_metrics(cat, p, incomplete))
            assert not M.success(cat, p, p)
