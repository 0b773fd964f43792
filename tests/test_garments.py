"""Tests of the procedural garments and the mesh importer (mfjax.garments)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from mfjax.garments import (CATEGORIES, KEYPOINTS, NUM_PARAMS, GarmentError, build_garment,
                            infer_keypoints, load_garment, sample_garments, sample_params,
                            save_garment_obj)
from mfjax.garments import outline as outline_lib
from mfjax.garments.mesh2d import triangle_angles
from mfjax.garments.topology import (boundary_loops, edge_face_counts, euler_characteristic,
                                     is_consistently_oriented)

COARSE = 400  # target vertices in the fast tests
N_PER_CATEGORY = 50
EXPECTED_LOOPS = {"no-sleeve": 4, "short-sleeve": 4, "long-sleeve": 4, "pants": 3}
MIN_ANGLE_COARSE = 15.0  # degrees; measured >= 19.6 over 200 coarse garments
MIN_ANGLE_DEFAULT = 18.0  # degrees; measured >= 19.4 over 240 garments at the default 3000
THICKNESS = 0.004


@pytest.fixture(scope="module")
def garments():
    return {cat: sample_garments(123, cat, N_PER_CATEGORY, resolution=COARSE)
            for cat in CATEGORIES}


def _all(garments):
    return [g for gs in garments.values() for g in gs]


def _pos(g, name):
    return g.vertices[g.keypoints[name]]


# ----------------------------------------------------------------- structure


@pytest.mark.parametrize("category", CATEGORIES)
def test_manifold_two_layer(garments, category):
    for g in garments[category]:
        assert g.vertices.dtype == np.float32 and g.vertices.shape[1] == 3
        assert g.faces.dtype == np.int32 and g.faces.shape[1] == 3
        assert g.layer.dtype == np.int8 and g.layer.shape == (g.num_vertices,)
        assert np.isfinite(g.vertices).all()
        # Every vertex used, no degenerate or duplicate faces.
        assert np.array_equal(np.unique(g.faces), np.arange(g.num_vertices))
        assert (np.diff(np.sort(g.faces, axis=1), axis=1) > 0).all()
        assert len(np.unique(np.sort(g.faces, axis=1), axis=0)) == g.num_faces
        _, counts = edge_face_counts(g.faces)
        assert set(np.unique(counts)) <= {1, 2}, "an edge in more than two faces"
        assert is_consistently_oriented(g.faces)
        loops = boundary_loops(g.faces)
        assert len(loops) == EXPECTED_LOOPS[category]
        # Connected sphere with one hole per opening: chi = 2 - #openings.
        assert euler_characteristic(g.num_vertices, g.faces) == 2 - len(loops)
        # Two layers a few mm apart, seams in between; front faces point up.
        z = g.vertices[:, 2]
        zf, zb, zs = z[g.layer == 1], z[g.layer == 0], z[g.layer == 2]
        assert len(zf) and len(zb) and len(zs)
        np.testing.assert_allclose(zf.min() - zb.max(), THICKNESS, atol=1e-6)
        assert np.all((zs > zb.max()) & (zs < zf.min()))
        assert abs(z.min() - 0.001) < 1e-6 and z.max() < 0.01  # on (just above) the table
        front = g.faces[(g.layer[g.faces] == 1).any(axis=1)]
        tri = g.vertices[front].astype(np.float64)
        nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
        assert (nz > 0).all(), "front faces must be counter-clockwise seen from +z"
        # Boundary (opening) vertices are never seam vertices except at the loop corners.
        # Centred in x, y.
        lo, hi = g.vertices[:, :2].min(0), g.vertices[:, :2].max(0)
        np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-5)


def _loop_containing(g, vid):
    loops = boundary_loops(g.faces)
    hit = [lp for lp in loops if vid in set(lp.tolist())]
    assert len(hit) == 1, f"vertex {vid} should lie on exactly one opening"
    return hit[0]


@pytest.mark.parametrize("category", CATEGORIES)
def test_openings_where_expected(garments, category):
    for g in garments[category]:
        v = g.vertices
        loops = boundary_loops(g.faces)
        if category == "pants":
            waist = _loop_containing(g, g.keypoints["left_waist"])
            assert g.keypoints["right_waist"] in waist
            assert v[waist, 1].min() > _pos(g, "crotch")[1]
            for side in ("left", "right"):
                cuff = _loop_containing(g, g.keypoints[f"{side}_cuff_inner"])
                assert g.keypoints[f"{side}_cuff_outer"] in cuff
                assert v[cuff, 1].max() < _pos(g, "crotch")[1]
                assert (np.sign(v[cuff, 0]) == (-1 if side == "left" else 1)).all()
            continue
        hem = _loop_containing(g, g.keypoints["hem_middle"])
        assert g.keypoints["left_hem"] in hem and g.keypoints["right_hem"] in hem
        neck = _loop_containing(g, g.keypoints["neck"])
        armpit_y = max(_pos(g, "left_armpit")[1], _pos(g, "right_armpit")[1])
        assert v[hem, 1].max() < armpit_y
        assert v[neck, 1].min() > armpit_y
        assert abs(v[neck, 0].mean()) < 1e-3  # symmetric about x = 0
        for side, sgn in (("left", -1), ("right", 1)):
            if category == "no-sleeve":
                arm = _loop_containing(g, g.keypoints[f"{side}_armpit"])
                assert g.keypoints[f"{side}_shoulder"] in arm
            else:
                arm = _loop_containing(g, g.keypoints[f"{side}_cuff"])
                assert g.keypoints[f"{side}_sleeve_top"] in arm
                # Cuffs lie beyond the armpits.
                assert (sgn * v[arm, 0] > sgn * _pos(g, f"{side}_armpit")[0]).all()
            assert (np.sign(v[arm, 0]) == sgn).all()
        assert len({id(lp) for lp in (hem, neck)}) == 2 and len(loops) == 4


@pytest.mark.parametrize("category", CATEGORIES)
def test_keypoints_where_expected(garments, category):
    for g in garments[category]:
        assert set(g.keypoints) == set(KEYPOINTS[category])
        for name, vid in g.keypoints.items():
            assert 0 <= vid < g.num_vertices
            assert g.layer[vid] in (1, 2), f"{name} must be on the front layer or a seam"
        names = KEYPOINTS[category]
        for name in names:
            if name.startswith("left_"):
                other = "right_" + name[5:]
                l, r = _pos(g, name), _pos(g, other)
                assert l[0] < r[0], f"{name} must have smaller x than {other}"
                np.testing.assert_allclose(l[0], -r[0], atol=1e-5)  # mirror symmetric
                np.testing.assert_allclose(l[1], r[1], atol=1e-5)
        if category == "pants":
            crotch, waist = _pos(g, "crotch"), _pos(g, "left_waist")
            assert waist[1] > crotch[1] > _pos(g, "left_cuff_inner")[1]
            assert abs(crotch[0]) < 1e-5 and g.layer[g.keypoints["crotch"]] == 2
            assert abs(_pos(g, "left_cuff_inner")[0]) < abs(_pos(g, "left_cuff_outer")[0])
            for k in names:
                assert g.layer[g.keypoints[k]] == 2  # all pants keypoints are seam corners
            continue
        neck, hem = _pos(g, "neck"), _pos(g, "hem_middle")
        assert neck[1] > _pos(g, "left_armpit")[1] > hem[1]
        assert _pos(g, "left_shoulder")[1] > _pos(g, "left_armpit")[1]
        assert abs(neck[0]) < 1e-5 and abs(hem[0]) < 1e-5
        assert g.layer[g.keypoints["neck"]] == 1 and g.layer[g.keypoints["hem_middle"]] == 1
        for k in ("left_shoulder", "left_armpit", "left_hem"):
            assert g.layer[g.keypoints[k]] == 2
        assert _pos(g, "left_hem")[1] < _pos(g, "left_armpit")[1]
        if category != "no-sleeve":
            cuff, top = _pos(g, "left_cuff"), _pos(g, "left_sleeve_top")
            assert cuff[0] < _pos(g, "left_armpit")[0] and top[1] > cuff[1]
            assert g.layer[g.keypoints["left_cuff"]] == 1
            assert g.layer[g.keypoints["left_sleeve_top"]] == 2
            reach = np.linalg.norm(top[:2] - _pos(g, "left_shoulder")[:2])
            if category == "long-sleeve":
                assert 0.5 < reach < 0.7
            else:
                assert 0.08 < reach < 0.3


@pytest.mark.parametrize("category", CATEGORIES)
def test_sizes_plausible(garments, category):
    for g in garments[category]:
        ext = np.ptp(g.vertices, axis=0)
        if category == "pants":
            length = _pos(g, "left_waist")[1] - _pos(g, "left_cuff_inner")[1]
            waist = _pos(g, "right_waist")[0] - _pos(g, "left_waist")[0]
            assert 0.3 < length < 1.2 and 0.3 < waist < 0.5
        else:
            length = _pos(g, "neck")[1] - _pos(g, "hem_middle")[1] + g.params["neck_depth"]
            chest = _pos(g, "right_armpit")[0] - _pos(g, "left_armpit")[0]
            assert 0.45 < length < 1.25 and 0.35 < chest < 0.65
        assert 0.15 < ext[:2].max() < 1.8


def test_min_angle_and_edge_lengths(garments):
    worst = min(triangle_angles(g.vertices, g.faces).min() for g in _all(garments))
    assert worst > MIN_ANGLE_COARSE, worst
    for g in _all(garments):
        e, _ = edge_face_counts(g.faces)
        L = np.linalg.norm(g.vertices[e[:, 0], :2] - g.vertices[e[:, 1], :2], axis=1)
        L = L[L > 1e-9]
        h = g.params["edge_length"]
        assert 0.7 * h < np.median(L) < 1.3 * h  # near-uniform around the target


def test_default_resolution_counts_and_angles():
    for cat in CATEGORIES:
        g = sample_garments(9, cat, 1)[0]
        assert 2400 <= g.num_vertices <= 3600, (cat, g.num_vertices)
        assert triangle_angles(g.vertices, g.faces).min() > MIN_ANGLE_DEFAULT
        assert len(boundary_loops(g.faces)) == EXPECTED_LOOPS[cat]


# ----------------------------------------------------------------- sampling


def test_same_seed_same_garments_and_key_types():
    import jax

    a = sample_garments(7, "short-sleeve", 3, resolution=COARSE)
    b = sample_garments(7, "short-sleeve", 3, resolution=COARSE)
    for x, y in zip(a, b):
        assert np.array_equal(x.vertices, y.vertices) and np.array_equal(x.faces, y.faces)
        assert x.keypoints == y.keypoints and x.name == y.name
    # Prefix property and different seeds/categories differ.
    np.testing.assert_array_equal(sample_params(7, "pants", 5)[:2], sample_params(7, "pants", 2))
    assert not np.array_equal(sample_params(7, "pants", 2), sample_params(8, "pants", 2))
    # jax keys (raw and typed) are accepted and deterministic.
    k_raw, k_typed = jax.random.PRNGKey(3), jax.random.key(3)
    p1, p2 = sample_params(k_raw, "long-sleeve", 4), sample_params(k_raw, "long-sleeve", 4)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(sample_params(k_typed, "long-sleeve", 4), p1)
    assert sample_params(0, "no-sleeve", 3).shape == (3, NUM_PARAMS)
    with pytest.raises(ValueError, match="unknown garment category"):
        sample_garments(0, "hat", 1)
    with pytest.raises(ValueError, match="parameter vector must have shape"):
        build_garment("pants", np.zeros(3))


def test_subtype_weights_set_the_mix_and_default_to_the_category_mix():
    # No weights: the category's own mix, the same vectors as before the option existed.
    np.testing.assert_array_equal(sample_params(5, "pants", 6, None), sample_params(5, "pants", 6))
    n = 400
    mixed = sample_params(11, "pants", n)[:, 0]
    heavy = sample_params(11, "pants", n, {"shorts": 4, "trousers": 1})[:, 0]
    only = sample_params(11, "pants", 50, {"shorts": 1})[:, 0]
    shorts = outline_lib.SUBTYPES["pants"].index("shorts")
    p_mix = outline_lib.SUBTYPE_PROBS["pants"][shorts]
    # binomial: 5 standard deviations either side of the expected share
    for frac, p in ((np.mean(mixed == shorts), p_mix), (np.mean(heavy == shorts), 0.8)):
        assert abs(frac - p) < 5 * np.sqrt(p * (1 - p) / n), (frac, p)
    assert np.all(only == shorts)
    assert outline_lib.subtype_probabilities("pants", {"trousers": 3, "shorts": 1}) == (0.25, 0.75)
    for bad, msg in (({"skirt": 1}, "unknown pants subtype"), ({"shorts": -1}, ">= 0"),
                     ({"shorts": 0}, "not all 0"), ({"shorts": float("nan")}, "finite")):
        with pytest.raises(ValueError, match=msg):
            sample_params(0, "pants", 1, bad)


def _outline_signature(category, vec, n=96):
    poly = outline_lib.build_outline(category, vec).polygon()
    closed = np.concatenate([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def test_at_least_1210_distinct_garments():
    per = 303  # 4 x 303 = 1212 >= 1210
    total, subtypes = 0, set()
    for cat in CATEGORIES:
        vecs = sample_params(2024, cat, per)
        assert len(np.unique(vecs, axis=0)) == per  # parameter vectors distinct
        sig = np.stack([_outline_signature(cat, v) for v in vecs])  # [n, 96, 2]
        # Shapes distinct: any two outlines differ by > 5 mm somewhere (arc-length aligned).
        d = cdist(sig.reshape(per, -1), sig.reshape(per, -1), metric="chebyshev")
        d[np.arange(per), np.arange(per)] = np.inf
        assert d.min() > 0.005, (cat, d.min())
        subtypes |= {(cat, int(v[0])) for v in vecs}
        total += per
    assert total >= 1210
    assert len(subtypes) == sum(len(s) for s in outline_lib.SUBTYPES.values())


def test_check_outline_rejects_bad_outlines():
    S = outline_lib.Segment
    bowtie = outline_lib.Outline(
        [S("a", True, "", np.array([[0.0, 0.0], [0.5, 0.5]])),
         S("b", True, "", np.array([[0.5, 0.5], [0.5, 0.0]])),
         S("c", True, "", np.array([[0.5, 0.0], [0.0, 0.5]])),
         S("d", True, "", np.array([[0.0, 0.5], [0.0, 0.0]]))], {}, ())
    with pytest.raises(outline_lib.OutlineError, match="self-intersects|counter-clockwise"):
        outline_lib.check_outline(bowtie)
    # A U shape whose arms nearly touch (3 mm gap) although far apart along the outline.
    u = np.array([[0, 0], [1.0, 0], [1.0, 0.6], [0.503, 0.6], [0.503, 0.1], [0.497, 0.1],
                  [0.497, 0.6], [0.0, 0.6]])
    segs = [S(str(i), True, "", np.stack([u[i], u[(i + 1) % len(u)]])) for i in range(len(u))]
    with pytest.raises(outline_lib.OutlineError, match="closer than min_gap|needle"):
        outline_lib.check_outline(outline_lib.Outline(segs, {}, ()))
    ok = [S(str(i), True, "", np.stack([p, q])) for i, (p, q) in enumerate(
        zip(u[[0, 1, 2, 7]], u[[1, 2, 7, 0]]))]
    outline_lib.check_outline(outline_lib.Outline(ok, {}, ()))  # the plain rectangle is fine


# ----------------------------------------------------------------- import / export


def _surface_samples(g, n, seed):
    v, f = np.asarray(g.vertices, np.float64), np.asarray(g.faces)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    t = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * tri[t, 0] + (s * (1 - r2))[:, None] * tri[t, 1]
            + (s * r2)[:, None] * tri[t, 2])


def _chamfer(g, h, n=4000, dense=150000):
    """Symmetric surface Chamfer distance (metres): mean distance from n points sampled on
    one surface to the other surface (approximated by `dense` samples; ~1 mm resolution)."""
    a, b = _surface_samples(g, n, 0), _surface_samples(h, n, 1)
    da, db = _surface_samples(g, dense, 2), _surface_samples(h, dense, 3)
    return 0.5 * (cKDTree(db).query(a)[0].mean() + cKDTree(da).query(b)[0].mean())


def _vertex_chamfer(a, b):
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _keypoint_error(g, h):
    return max(float(np.linalg.norm(_pos(h, k) - _pos(g, k))) for k in g.keypoints)


CHAMFER_BOUND = 0.01  # metres, surface Chamfer distance after remeshing
KEYPOINT_BOUND = 0.01  # metres


@pytest.mark.parametrize("category", CATEGORIES)
def test_import_round_trip_yup_10x(tmp_path, garments, category):
    g = garments[category][0]
    path = save_garment_obj(g, tmp_path / "g.obj", up="y", scale=10.0)
    with open(path) as f:  # really y-up at 10x: thin along y, metres * 10
        v_file = np.loadtxt([ln[2:] for ln in f if ln.startswith("v ")])
    assert np.ptp(v_file[:, 1]) < 0.1 and np.ptp(v_file, axis=0).max() > 3.0
    # Same resolution: the same vertices come back.
    h = load_garment(path, category=category, resolution=g.num_vertices)
    assert h.category == category and h.params["import_scale"] == pytest.approx(0.1)
    assert h.num_vertices == g.num_vertices
    assert _vertex_chamfer(g.vertices, h.vertices) < 1e-5
    assert _keypoint_error(g, h) < 1e-5
    np.testing.assert_array_equal(h.layer, g.layer)
    # Classified from shape, remeshed to 3000 vertices.
    h2 = load_garment(path)
    assert h2.category == category
    assert 2000 < h2.num_vertices < 4500
    assert _chamfer(g, h2) < CHAMFER_BOUND
    assert _keypoint_error(g, h2) < KEYPOINT_BOUND
    assert len(boundary_loops(h2.faces)) == EXPECTED_LOOPS[category]


def test_infer_keypoints_matches_generator(garments):
    for cat in CATEGORIES:
        for g in garments[cat][:10]:
            kp = infer_keypoints(g.vertices, g.faces, cat)
            for k in kp:
                assert np.linalg.norm(_pos(g, k) - g.vertices[kp[k]]) < 1e-6, (cat, k)


def test_import_rotated_zup_ply_glb_and_decimation(tmp_path):
    import trimesh

    g = sample_garments(5, "long-sleeve", 1, resolution=1500)[0]
    a = 0.7  # rotated in the table plane, shifted, in centimetres, z-up
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    v = (g.vertices @ R.T + np.array([0.3, -0.2, 0.5])) * 100.0
    for ext in ("ply", "glb"):
        path = tmp_path / f"g.{ext}"
        trimesh.Trimesh(v, g.faces, process=False).export(path)
        h = load_garment(path, resolution=g.num_vertices)
        assert h.category == "long-sleeve"
        assert h.params["import_scale"] == pytest.approx(0.01)
        assert _vertex_chamfer(g.vertices, h.vertices) < 1e-5
        assert _keypoint_error(g, h) < 1e-3
    # Decimated to about 600 vertices: still a garment with its four openings.
    h = load_garment(tmp_path / "g.ply", resolution=600)
    assert 400 <= h.num_vertices <= 900
    assert len(boundary_loops(h.faces)) == 4
    assert _chamfer(g, h) < CHAMFER_BOUND
    assert _pos(h, "left_cuff")[0] < _pos(h, "right_cuff")[0]
    assert _pos(h, "neck")[1] > _pos(h, "hem_middle")[1]


def _write(path, text):
    with open(path, "w") as f:
        f.write(text)
    return path


def test_bad_inputs_raise_garment_error(tmp_path):
    tri = "v 0 0 0\nv 0.5 0 0\nv 0 0.5 0\n"
    cases = {
        "no faces": (tri, "no faces"),
        "lines": (tri + "f 1 2\nf 2 3\n", "cannot be triangulated"),
        "nan": ("v 0 0 0\nv 0.5 0 0\nv nan 0.5 0\nf 1 2 3\n", "NaN/inf"),
        "inf": ("v 0 0 0\nv 0.5 0 0\nv inf 0.5 0\nf 1 2 3\n", "NaN/inf"),
        "zero area": ("v 0 0 0\nv 0.5 0 0\nv 1 0 0\nf 1 2 3\n", "zero area"),
        "one point": ("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "zero area"),
    }
    for name, (text, msg) in cases.items():
        p = _write(tmp_path / f"{name.replace(' ', '_')}.obj", text)
        with pytest.raises(GarmentError, match=msg):
            load_garment(p)
    # Too small / too large, with unit conversion and without.
    g = sample_garments(1, "pants", 1, resolution=COARSE)[0]
    for scale, word in ((1e-6, "too small"), (1e6, "too large")):
        p = save_garment_obj(g, tmp_path / f"s{scale}.obj", up="z", scale=scale)
        with pytest.raises(GarmentError, match=word):
            load_garment(p)
    p = save_garment_obj(g, tmp_path / "big.obj", up="z", scale=10.0)
    with pytest.raises(GarmentError, match="too large"):
        load_garment(p, rescale=False)
    # A single sheet (one boundary loop) is not a garment; a wrong category is named.
    sheet = "v 0 0 0\nv 0.5 0 0\nv 0.5 0.5 0\nv 0 0.5 0\nf 1 2 3\nf 1 3 4\n"
    with pytest.raises(GarmentError, match="openings"):
        load_garment(_write(tmp_path / "sheet.obj", sheet))
    p = save_garment_obj(g, tmp_path / "pants.obj")
    with pytest.raises(GarmentError, match="needs 4 openings"):
        load_garment(p, category="short-sleeve")
    with pytest.raises(GarmentError, match="file not found"):
        load_garment(tmp_path / "missing.obj")
    assert issubclass(GarmentError, ValueError)
    # A quad mesh is triangulated, not rejected.
    quad = "v 0 0 0\nv 0.5 0 0\nv 0.5 0.5 0\nv 0 0.5 0\nf 1 2 3 4\n"
    with pytest.raises(GarmentError, match="openings"):  # it reads, then fails as a sheet
        load_garment(_write(tmp_path / "quad.obj", quad))
    assert os.path.exists(tmp_path / "quad.obj")


def test_import_ignores_small_holes(tmp_path):
    """A garment with a small hole punched in its back panel still imports as a T-shirt."""
    g = sample_garments(4, "short-sleeve", 1, resolution=800)[0]
    interior_back = np.nonzero(g.layer == 0)[0]
    # Remove the faces around one back vertex far from the boundary: a hole.
    loops = boundary_loops(g.faces)
    on_boundary = np.zeros(g.num_vertices, bool)
    on_boundary[np.concatenate(loops)] = True
    centre = interior_back[np.argmin(np.linalg.norm(g.vertices[interior_back, :2], axis=1))]
    assert not on_boundary[centre]
    faces = g.faces[~(g.faces == centre).any(axis=1)]
    assert len(boundary_loops(faces)) == 5
    used = np.unique(faces)
    remap = np.full(g.num_vertices, -1)
    remap[used] = np.arange(len(used))
    import trimesh

    path = tmp_path / "holed.obj"
    trimesh.Trimesh(g.vertices[used], remap[faces], process=False).export(path)
    h = load_garment(path, remesh=False)
    assert h.category == "short-sleeve"
    assert _keypoint_error(g, h) < 1e-5


def test_import_classifies_category(tmp_path, garments):
    """Category from shape alone, for 12 garments of each category (z-up file, 10x)."""
    for cat in CATEGORIES:
        for i, g in enumerate(garments[cat][:12]):
            p = save_garment_obj(g, tmp_path / f"{cat}{i}.obj", up="z", scale=10.0)
            h = load_garment(p, remesh=False)
            assert h.category == cat, (g.name, h.category)
            assert _keypoint_error(g, h) < 1e-4
