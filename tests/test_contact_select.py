"""Contact selection (NMS, grouping, picking, masks, "w/o MF") and geometry vs NumPy."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import geometry
from mfjax.control import contact as ct


# ---------------------------------------------------------------- NumPy references

def np_normalize(points):
    c = points.mean(0)
    rel = points - c
    s = np.sqrt((rel ** 2).sum(1).max())
    return rel / s, c, s


def np_nms(points, heat, mask, cfg, capacity):
    n = len(points)
    k = max(1, min(n, math.ceil(cfg.top_fraction * n)))
    score = np.where(mask, heat, -np.inf)
    order = np.argsort(-score, kind="stable")[:k]
    order = [i for i in order if np.isfinite(score[i])]
    out = []
    for r, i in enumerate(order):
        d = np.sqrt(((points[order] - points[i]) ** 2).sum(1))
        near = [j for j, dj in zip(order, d) if j != i and dj <= cfg.nms_radius]
        higher = [j for j in near if order.index(j) < r]
        if not higher and len(near) >= cfg.nms_min_neighbors:
            out.append(i)
    out = out[:capacity]
    valid = [True] * len(out) + [False] * (capacity - len(out))
    return np.array(out + [-1] * (capacity - len(out))), np.array(valid)


def np_group(pos, dirs, valid, pthr, dthr, sample_id=None):
    seeds, label = [], []
    for i in range(len(pos)):
        if not valid[i]:
            label.append(len(pos))
            continue
        ok = [j for j in seeds
              if np.linalg.norm(pos[i] - pos[j]) <= pthr
              and np.linalg.norm(dirs[i] - dirs[j]) <= dthr]
        if sample_id is not None:
            # A group holding an earlier entry of i's sample is closed; the nearest seed.
            ok = [j for j in ok if not any(label[k] == j and sample_id[k] == sample_id[i]
                                           for k in range(i))]
            ok = sorted(ok, key=lambda j: (np.sum((pos[i] - pos[j]) ** 2), j))
        if ok:
            label.append(ok[0])
        else:
            seeds.append(i)
            label.append(i)
    label = np.array(label)
    size = np.array([(label == j).sum() for j in range(len(pos))])
    return label, size


def np_select(points, heat, direction, mask, num_grippers, cfg):
    """The whole selection, loop by loop. Returns (vertex ids, confidences, valid)."""
    pn, c, s = np_normalize(points.astype(np.float64))
    idx, ok, dirs = [], [], []
    for h, d in zip(heat, direction):
        i, v = np_nms(pn, h, mask, cfg, num_grippers)
        idx += list(np.maximum(i, 0))
        ok += list(v)
        dirs += list(d[np.maximum(i, 0)])
    idx, ok, dirs = np.array(idx), np.array(ok), np.array(dirs, np.float64)
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
    pos = pn[idx]
    sid = np.arange(len(pos)) // num_grippers if cfg.one_vote_per_sample else None
    label, size = np_group(pos, dirs, ok, cfg.group_position_threshold,
                           cfg.group_direction_threshold, sid)
    groups = [j for j in range(len(pos)) if size[j] > 0]
    if not groups:
        return [], [], []
    mean = {j: pos[label == j].mean(0) for j in groups}
    first = max(groups, key=lambda j: (size[j], -j))
    chosen = [first]
    if num_grippers == 2:
        others = [j for j in groups if j != first
                  and np.linalg.norm(mean[j] - mean[first]) > cfg.min_separation]
        if others:
            chosen.append(max(others, key=lambda j: (size[j], -j)))
    out_v, out_c = [], []
    for g in chosen:
        members = np.where(label == g)[0]
        m = members[np.argmin(((pos[members] - mean[g]) ** 2).sum(1))]
        out_v.append(int(idx[m]))
        out_c.append(int(size[g]))
    return out_v, out_c, chosen


# ---------------------------------------------------------------- fixtures

def blob_heat(rng, points_n, num_samples, centres, sigma=0.15, noise=0.05):
    """Heatmaps with Gaussian blobs around one of `centres` per sample, plus noise."""
    heats = []
    for s in range(num_samples):
        c = centres[rng.integers(len(centres), size=2)]
        d2 = ((points_n[:, None, :] - c[None]) ** 2).sum(-1)
        h = np.exp(-d2 / (2 * sigma ** 2)).max(1) + noise * rng.random(len(points_n))
        heats.append(h)
    return np.array(heats, np.float32)


def random_cloud(rng, n):
    pts = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    pts[:, 1] *= 1.3
    pts[:, 2] = 0.01 * rng.random(n)
    return pts


@pytest.fixture(scope="module")
def jit_nms():
    return jax.jit(ct.nms, static_argnames=("config", "capacity"))


@pytest.fixture(scope="module")
def jit_select():
    return jax.jit(ct.select_from_predictions, static_argnames=("num_grippers", "config"))


# ---------------------------------------------------------------- tests

@pytest.mark.parametrize("seed", range(4))
def test_nms_matches_numpy(jit_nms, seed):
    rng = np.random.default_rng(seed)
    n = 400
    pts = random_cloud(rng, n)
    pn, _, _ = np_normalize(pts)
    cfg = ct.SelectionConfig(nms_min_neighbors=int(rng.integers(0, 8)),
                             nms_radius=float(rng.uniform(0.1, 0.3)),
                             top_fraction=float(rng.uniform(0.05, 0.3)))
    heat = blob_heat(rng, pn, 1, pn[rng.integers(n, size=4)], noise=0.3)[0]
    mask = rng.random(n) < 0.8
    got_i, got_v = jit_nms(jnp.asarray(pn, jnp.float32), heat, mask, cfg, 6)
    want_i, want_v = np_nms(pn, heat, mask, cfg, 6)
    np.testing.assert_array_equal(np.asarray(got_v), want_v)
    np.testing.assert_array_equal(np.asarray(got_i), want_i)
    assert want_v.sum() >= 1  # the test exercises real peaks


def test_neighbour_counts_loop_equals_matrix():
    """The CPU's loop and the accelerators' [k, k] matrix give the same NMS counts
    (batched as under the ensemble's vmap; far-away padding slots included)."""
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (6, 205, 3)).astype(np.float32)
    p[:, -7:] = 1e4 * (1.0 + np.arange(198, 205, dtype=np.float32))[:, None]
    f = jax.jit(jax.vmap(ct._neighbour_counts, (0, None, None)), static_argnums=(1, 2))
    a, b = f(p, 0.3, True), f(p, 0.3, False)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    d = np.sqrt(((p[0][:, None] - p[0][None]) ** 2).sum(-1)) <= 0.3
    np.testing.assert_array_equal(np.asarray(a[0][0]), d.sum(1) - 1)
    np.testing.assert_array_equal(np.asarray(a[1][0]), np.tril(d, -1).sum(1))
    assert 0 < float(a[1][0].mean()) < 10  # both numbers are exercised


def test_nms_min_neighbors_rejects_isolated_spike(jit_nms):
    rng = np.random.default_rng(7)
    pts = random_cloud(rng, 300)
    pn, _, _ = np_normalize(pts)
    heat = np.zeros(300, np.float32)
    heat[5] = 10.0  # a lone spike, its neighbours cold
    heat += 0.01 * rng.random(300).astype(np.float32)
    cfg = ct.SelectionConfig(top_fraction=0.02, nms_min_neighbors=3)
    idx, ok = jit_nms(jnp.asarray(pn), heat, np.ones(300, bool), cfg, 2)
    assert 5 not in np.asarray(idx)[np.asarray(ok)]
    cfg0 = ct.SelectionConfig(top_fraction=0.02, nms_min_neighbors=0)
    idx, ok = jit_nms(jnp.asarray(pn), heat, np.ones(300, bool), cfg0, 2)
    assert int(idx[0]) == 5 and bool(ok[0])


@pytest.mark.parametrize("parallel", [False, True], ids=["loop", "sweeps"])
@pytest.mark.parametrize("seed", range(4))
def test_greedy_group_matches_numpy(seed, parallel, monkeypatch):
    """Both ways of solving the greedy recursion: the CPU's sequential loop and the
    accelerators' parallel sweeps to a fixed point (forced here)."""
    from mfjax import geometry
    if parallel:
        monkeypatch.setattr(geometry, "sequential_unroll", lambda: 16)
    rng = np.random.default_rng(100 + seed)
    m = 120
    # Clustered entries so that groups have several members.
    centres = rng.normal(size=(5, 3))
    pos = centres[rng.integers(5, size=m)] + 0.3 * rng.normal(size=(m, 3))
    dirs = rng.normal(size=(m, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    valid = rng.random(m) < 0.9
    group = jax.jit(ct.greedy_group, static_argnums=(3, 4))
    label, size = group(pos.astype(np.float32), dirs.astype(np.float32), valid, 0.5, 1.0)
    want_label, want_size = np_group(pos, dirs, valid, 0.5, 1.0)
    np.testing.assert_array_equal(np.asarray(label), want_label)
    np.testing.assert_array_equal(np.asarray(size), want_size)
    assert want_size.max() >= 3
    # One vote per sample: entries 2s, 2s+1 (one sample's two peaks) never share a group.
    # Half of the pairs are near each other, so that the constraint bites.
    close = np.repeat(rng.random(m // 2) < 0.5, 2) & (np.arange(m) % 2 == 1)
    pos[close] = pos[np.where(close)[0] - 1] + 0.05 * rng.normal(size=(close.sum(), 3))
    dirs[close] = dirs[np.where(close)[0] - 1]
    sid = np.arange(m) // 2
    label, size = group(pos.astype(np.float32), dirs.astype(np.float32), valid, 0.5, 1.0,
                        sid.astype(np.int32))
    want_label, want_size = np_group(pos, dirs, valid, 0.5, 1.0, sid)
    np.testing.assert_array_equal(np.asarray(label), want_label)
    np.testing.assert_array_equal(np.asarray(size), want_size)
    pair = valid[0::2] & valid[1::2]
    assert (want_label[0::2][pair] != want_label[1::2][pair]).all()
    # The constraint bites on these inputs (some pair would share a group without it).
    free, _ = np_group(pos, dirs, valid, 0.5, 1.0)
    assert (free[0::2][pair] == free[1::2][pair]).any()


def test_greedy_group_sweeps_reach_the_loop_on_a_chain(monkeypatch):
    """The worst case for the sweeps: entries on a line, each compatible only with its
    neighbours, so entry i's role depends on all before it (seeds alternate) and the
    fixed point needs about m sweeps; the cap must still give the loop's answer, with
    and without one vote per sample."""
    from mfjax import geometry
    m = 64
    pos = np.zeros((m, 3), np.float32)
    pos[:, 0] = 0.4 * np.arange(m)
    dirs = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (m, 1))
    valid = np.ones(m, bool)
    sid = (np.arange(m) // 3).astype(np.int32)

    def run():
        f = jax.jit(lambda p, d, v, s: (ct.greedy_group(p, d, v, 0.5, 1.0),
                                        ct.greedy_group(p, d, v, 0.5, 1.0, s)))
        return [np.asarray(a) for pair in f(pos, dirs, valid, sid) for a in pair]

    loop = run()
    monkeypatch.setattr(geometry, "sequential_unroll", lambda: 16)
    sweeps = run()
    for a, b in zip(loop, sweeps):
        np.testing.assert_array_equal(a, b)
    want_label, _ = np_group(pos, dirs, valid, 0.5, 1.0)
    np.testing.assert_array_equal(loop[0], want_label)
    assert (loop[0][0::2] == np.arange(0, m, 2)).all()  # alternate seeds: a deep chain


def test_one_vote_keeps_two_close_contacts(jit_select):
    """Two grasp points closer than group_position_threshold (the corners of a narrow
    bottom edge): one vote per sample keeps both; the paper's grouping merges them into
    one group and loses the second contact."""
    rng = np.random.default_rng(11)
    n, s = 400, 16
    pts = random_cloud(rng, n)
    pn, _, _ = np_normalize(pts)
    a, b = np.argmin(((pn - [-0.2, -0.6, 0]) ** 2).sum(1)), np.argmin(((pn - [0.2, -0.6, 0]) ** 2).sum(1))
    d2 = ((pn[:, None] - pn[[a, b]][None]) ** 2).sum(-1)
    heat = np.repeat(np.exp(-d2 / (2 * 0.05 ** 2)).max(1)[None], s, 0).astype(np.float32)
    heat += 0.01 * rng.random(heat.shape).astype(np.float32)
    direction = np.tile(np.array([0.0, 1.0, 0.0], np.float32), (s, n, 1))
    mask = np.ones(n, bool)
    cfg = ct.SelectionConfig(nms_min_neighbors=3, min_separation=0.167)
    got = jit_select(pts, heat, direction, mask, 2, cfg)
    assert np.asarray(got.valid).all()
    assert np.asarray(got.confidence).tolist() == [s, s]
    chosen = {int(v) for v in np.asarray(got.vertex_index)}
    near = lambda i, c: np.linalg.norm(pts[i] - pts[c]) <= 0.03
    assert any(near(v, a) for v in chosen) and any(near(v, b) for v in chosen)
    old = jit_select(pts, heat, direction, mask, 2,
                     dataclasses.replace(cfg, one_vote_per_sample=False))
    assert not bool(old.valid[1]) and int(old.confidence[0]) == 2 * s


@pytest.mark.parametrize("seed,num_grippers", [(0, 1), (1, 2), (2, 2), (3, 1)])
def test_select_matches_numpy(jit_select, seed, num_grippers):
    rng = np.random.default_rng(200 + seed)
    n, s = 300, 24
    pts = random_cloud(rng, n)
    pn, c, sc = np_normalize(pts)
    centres = pn[rng.integers(n, size=3)]
    heat = blob_heat(rng, pn, s, centres, noise=0.1)
    direction = rng.normal(size=(s, n, 3)).astype(np.float32)
    direction[:, :, 0] += 2.0  # mostly +x, so groups agree in direction
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    mask = np.ones(n, bool)
    # (seed 2: the paper's grouping, without one vote per sample)
    cfg = ct.SelectionConfig(nms_min_neighbors=3, one_vote_per_sample=seed != 2)
    got = jit_select(pts, heat, direction, mask, num_grippers, cfg)
    want_v, want_c, _ = np_select(pts, heat, direction, mask, num_grippers, cfg)
    gv = np.asarray(got.vertex_index)[np.asarray(got.valid)]
    gc = np.asarray(got.confidence)[np.asarray(got.valid)]
    # Output slots are ordered left to right; compare as sets of (vertex, size).
    assert sorted(zip(gv.tolist(), gc.tolist())) == sorted(zip(want_v, want_c))
    assert len(want_v) == num_grippers
    # World units: the position is the chosen cloud point.
    for slot in range(2):
        if got.valid[slot]:
            np.testing.assert_allclose(got.position[slot], pts[got.vertex_index[slot]])
            assert abs(np.linalg.norm(got.direction[slot]) - 1) < 1e-5
    if num_grippers == 2:
        assert got.position[0, 0] <= got.position[1, 0]
    else:
        assert not bool(got.valid[1]) and int(got.vertex_index[1]) == -1


def test_select_respects_region_mask(jit_select):
    rng = np.random.default_rng(5)
    n, s = 300, 16
    pts = random_cloud(rng, n)
    pn, _, _ = np_normalize(pts)
    # The strongest blobs are in the upper half; the mask allows only the lower half.
    heat = blob_heat(rng, pn, s, np.array([[0.0, 0.6, 0.0], [0.3, -0.5, 0.0]]), noise=0.05)
    direction = np.tile(np.array([0.0, 1.0, 0.0], np.float32), (s, n, 1))
    mask = np.asarray(ct.lower_half_mask(jnp.asarray(pts)))
    assert mask.sum() > 0 and (~mask).sum() > 0
    np.testing.assert_array_equal(mask, pts[:, 1] <= 0.5 * (pts[:, 1].min() + pts[:, 1].max()))
    got = jit_select(pts, heat, direction, mask, 2, ct.SelectionConfig(nms_min_neighbors=3))
    assert bool(got.valid[0])
    for slot in range(2):
        if got.valid[slot]:
            assert mask[int(got.vertex_index[slot])]
    # An empty mask gives no contact, flagged invalid.
    none = jit_select(pts, heat, direction, np.zeros(n, bool), 2, ct.SelectionConfig())
    assert not np.asarray(none.valid).any()
    np.testing.assert_array_equal(np.asarray(none.vertex_index), [-1, -1])


def test_keep_grasp_mask():
    rng = np.random.default_rng(6)
    pts = random_cloud(rng, 500)
    pn, c, s = np_normalize(pts)
    prev = ct.Contacts(position=jnp.asarray(pts[[3, 40]]), direction=jnp.zeros((2, 3)),
                       vertex_index=jnp.asarray([3, 40]), confidence=jnp.asarray([5, 0]),
                       valid=jnp.asarray([True, False]), group_mean=jnp.zeros((2, 3)))
    cfg = ct.SelectionConfig(keep_radius=0.2)
    mask = np.asarray(ct.keep_grasp_mask(jnp.asarray(pts), prev, cfg))
    want = np.linalg.norm(pn - pn[3], axis=1) <= 0.2
    np.testing.assert_array_equal(mask, want)
    none = prev.replace(valid=jnp.asarray([False, False]))
    assert np.asarray(ct.keep_grasp_mask(jnp.asarray(pts), none, cfg)).all()


def test_without_model_ablation():
    rng = np.random.default_rng(8)
    n = 400
    pts = random_cloud(rng, n)
    tgt = pts.copy()
    moving = pts[:, 0] < -0.15  # the left strip moves up and right
    tgt[moving] += np.array([0.2, 0.0, 0.1], np.float32) * (1 + 0.1 * rng.random((moving.sum(), 1)))
    f = jax.jit(ct.select_without_model, static_argnames=("num_grippers", "num_samples", "config"))
    cfg = ct.SelectionConfig(motion_fraction=0.1)
    got = f(pts, tgt, jax.random.PRNGKey(0), 1, np.ones(n, bool), num_samples=64, config=cfg)
    assert bool(got.valid[0]) and not bool(got.valid[1])
    v = int(got.vertex_index[0])
    mag = np.linalg.norm(tgt - pts, axis=1)
    assert mag[v] >= np.sort(mag)[-math.ceil(0.1 * n)]  # among the most-moving points
    motion = (tgt - pts)[v]
    np.testing.assert_allclose(got.direction[0], motion / np.linalg.norm(motion), atol=1e-5)
    # Region mask: forbid the moving strip -> nothing moves -> no valid contact.
    none = f(pts, tgt, jax.random.PRNGKey(0), 2, ~moving, num_samples=64, config=cfg)
    assert not np.asarray(none.valid).any()


def test_motion_fraction_matches_numpy():
    rng = np.random.default_rng(9)
    n = 300
    pts = random_cloud(rng, n)
    tgt = pts + rng.normal(0, 0.05, (n, 3)).astype(np.float32)
    region = rng.random(n) < 0.7
    mag = np.linalg.norm(tgt - pts, axis=1)
    got = np.asarray(ct.motion_fraction(jnp.asarray(pts), jnp.asarray(tgt), jnp.asarray(region)))
    np.testing.assert_allclose(got, mag / mag[region].max(), rtol=1e-5)
    # A still region: every point counts as moving (nothing to prefer).
    still = np.asarray(ct.motion_fraction(jnp.asarray(pts), jnp.asarray(pts), jnp.asarray(region)))
    np.testing.assert_array_equal(still, np.ones(n))
    for name in ("min_motion_fraction", "primary_min_motion"):
        with pytest.raises(ValueError, match=name):
            ct.SelectionConfig(**{name: 1.0})


def _two_pass_case(seed, shoulder_moves):
    """A cloud whose strongest heat (two 'shoulder' blobs) lies where the target barely
    moves (unless shoulder_moves), with weaker blobs at a moving 'cuff' and 'hem'."""
    rng = np.random.default_rng(seed)
    n, s = 600, 24
    pts = random_cloud(rng, n)
    pn, _, _ = np_normalize(pts)
    centres = {"shoulder": [-0.5, 0.6, 0.0], "neck": [0.1, 0.6, 0.0],
               "cuff": [-0.7, -0.2, 0.0], "hem": [-0.3, -0.7, 0.0]}
    amp = {"shoulder": 1.0, "neck": 1.0, "cuff": 0.7, "hem": 0.6}
    d2 = {k: ((pn - np.array(c)) ** 2).sum(1) for k, c in centres.items()}
    heat = np.stack([np.max([amp[k] * np.exp(-d2[k] / (2 * 0.15 ** 2)) for k in centres], 0)
                     + 0.02 * rng.random(n) for _ in range(s)]).astype(np.float32)
    direction = np.tile(np.array([0.0, 1.0, 0.0], np.float32), (s, n, 1))
    moving = ["cuff", "hem"] + (["shoulder"] if shoulder_moves else [])
    tgt = pts.copy()
    for k, w in zip(moving, (1.0, 0.3, 0.8)):
        tgt[d2[k] < 0.3 ** 2, 0] += 0.2 * w
    return pts, tgt, heat, direction


@pytest.mark.parametrize("shoulder_moves", [False, True])
def test_select_moving_two_passes(jit_select, shoulder_moves):
    pts, tgt, heat, direction = _two_pass_case(11, shoulder_moves)
    n = len(pts)
    region = np.ones(n, bool)
    cfg = ct.SelectionConfig(nms_min_neighbors=3, primary_min_motion=0.5)
    motion = np.asarray(ct.motion_fraction(jnp.asarray(pts), jnp.asarray(tgt), jnp.asarray(region)))

    def select_in(mask, ng):
        return jit_select(pts, heat, direction, mask, ng, cfg)

    got = jax.jit(lambda m: ct.select_moving(select_in, jnp.asarray(pts), jnp.asarray(motion),
                                             m, 2, cfg))(jnp.asarray(region))
    plain = select_in(region, 2)
    pi = np.asarray(plain.vertex_index)
    if (motion[pi[np.asarray(plain.valid)]] >= 0.5).any():
        want_idx = pi
        assert shoulder_moves
    else:
        assert not shoulder_moves
        # By hand: the first contact among the moving points, the second anywhere farther
        # than min_separation from its group, slots left to right.
        first = select_in(region & (motion >= 0.5), 1)
        pn, c, sc = np_normalize(pts)
        mean_n = (np.asarray(first.group_mean[0]) - c) / sc
        far = ((pn - mean_n) ** 2).sum(1) > cfg.min_separation ** 2
        second = select_in(region & far, 1)
        ids = [int(first.vertex_index[0]), int(second.vertex_index[0])]
        want_idx = np.array(sorted(ids, key=lambda i: pts[i, 0]))
        assert motion[ids[0]] >= 0.5 and motion[ids[1]] < 0.5  # the cuff, then a shoulder
    np.testing.assert_array_equal(np.asarray(got.vertex_index), want_idx)
    assert np.asarray(got.valid).all()
    assert (motion[np.asarray(got.vertex_index)] >= 0.5).any()


def test_select_validates_inputs():
    with pytest.raises(ValueError, match="num_grippers"):
        ct.select_from_predictions(jnp.zeros((10, 3)), jnp.zeros((2, 10)),
                                   jnp.zeros((2, 10, 3)), jnp.ones(10, bool), 3)
    with pytest.raises(ValueError, match="shapes"):
        ct.select_from_predictions(jnp.zeros((10, 3)), jnp.zeros((2, 11)),
                                   jnp.zeros((2, 10, 3)), jnp.ones(10, bool), 1)
    with pytest.raises(ValueError, match="top_fraction"):
        ct.SelectionConfig(top_fraction=0.0)


# ---------------------------------------------------------------- geometry

def test_knn_matches_numpy():
    rng = np.random.default_rng(9)
    pts = rng.normal(size=(300, 3)).astype(np.float32)
    q = rng.normal(size=(50, 3)).astype(np.float32)
    idx, d2 = jax.jit(geometry.knn, static_argnums=2)(pts, q, 7)
    ref = ((q[:, None].astype(np.float64) - pts[None]) ** 2).sum(-1)
    want = np.argsort(ref, axis=1)[:, :7]
    np.testing.assert_array_equal(np.asarray(idx), want)
    np.testing.assert_allclose(np.asarray(d2), np.take_along_axis(ref, want, 1), atol=1e-5)
    with pytest.raises(ValueError, match="k must be"):
        geometry.knn(pts, q, 301)


def test_ball_knn():
    rng = np.random.default_rng(10)
    pts = rng.uniform(-1, 1, size=(400, 3)).astype(np.float32)
    c = pts[:20]
    idx = np.asarray(jax.jit(geometry.ball_knn, static_argnums=(2, 3))(pts, c, 0.4, 16))
    d = np.linalg.norm(c[:, None] - pts[None], axis=-1)
    for r in range(20):
        inside = np.where(d[r] < 0.4)[0]
        got = set(idx[r].tolist())
        if len(inside) <= 16:
            assert got == set(inside.tolist())
        else:
            assert got == set(np.argsort(d[r])[:16].tolist())


def test_normals_analytic():
    rng = np.random.default_rng(11)
    # A tilted plane z = 0.3 x - 0.2 y: normal (-0.3, 0.2, 1)/|.|, upward.
    xy = rng.uniform(-1, 1, size=(500, 2))
    pts = np.c_[xy, 0.3 * xy[:, 0] - 0.2 * xy[:, 1]].astype(np.float32)
    n = np.asarray(jax.jit(geometry.estimate_normals, static_argnums=1)(pts, 12))
    want = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(n, np.tile(want, (500, 1)), atol=1e-3)
    # The upper hemisphere of a unit sphere: normal = the position (already upward).
    v = rng.normal(size=(3000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v[:, 2] > 0.2].astype(np.float32)
    n = np.asarray(geometry.estimate_normals(jnp.asarray(v), 10))
    assert np.min(np.sum(n * v, axis=1)) > 0.98
    assert (n[:, 2] >= 0).all()


def test_normalize_cloud():
    rng = np.random.default_rng(12)
    pts = rng.normal(size=(100, 3)).astype(np.float32) * 0.2 + 1.0
    xyz, c, s = geometry.normalize_cloud(jnp.asarray(pts))
    pn, c2, s2 = np_normalize(pts.astype(np.float64))
    np.testing.assert_allclose(xyz, pn, atol=1e-5)
    np.testing.assert_allclose(float(s), s2, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(xyz) * float(s) + np.asarray(c), pts, atol=1e-5)


def test_accelerators_unrolled_loops_give_the_same_results(monkeypatch):
    """FPS unrolls its loop on accelerators (`geometry.sequential_unroll`), the greedy
    grouping solves its recursion by parallel sweeps there, and the binary searches of the ball query and the
    simulator's neighbour build run unrolled (`geometry.searchsorted`); on the CPU forced
    to the accelerators' paths, they return what the plain loops return (fresh
    functions, so nothing comes from a cache)."""
    from mfjax import geometry, sim
    from mfjax.models import pointnet2 as pn2
    from mfjax.sim import collision
    rng = np.random.default_rng(11)
    cloud = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    m = 120
    pos = rng.normal(size=(m, 3)).astype(np.float32)
    dirs = rng.normal(size=(m, 3)).astype(np.float32)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    valid = rng.random(m) < 0.9
    sid = (np.arange(m) // 2).astype(np.int32)

    def run():
        fps = jax.jit(lambda p: pn2.farthest_point_sample(p, 64, jax.random.key(1)))
        group = jax.jit(lambda p, d, v: ct.greedy_group(p, d, v, 0.8, 1.0))
        group_sid = jax.jit(lambda p, d, v, s: ct.greedy_group(p, d, v, 0.8, 1.0, s))
        ball = jax.jit(lambda p: pn2.ball_query(p, p[:40], 0.4, 16))
        build = jax.jit(lambda x, vm, ex: collision.build_neighbours_slot_major(
            x, vm, ex, 0.03, model.cell_capacity, model.neighbour_capacity)[:2])
        lists = build(cloth.T, model.vertex_mask, model.exclude_nbr.T)
        return [np.asarray(a) for a in (fps(cloud), *group(pos, dirs, valid),
                                       *group_sid(pos, dirs, valid, sid), ball(cloud),
                                       *lists)]

    v, f, _ = sim.two_layer_cloth(8, 8, 0.02)
    model = sim.build_model(v, f, sim.SimParams())
    cloth = (v + rng.normal(scale=0.004, size=v.shape)).astype(np.float32)

    assert geometry.sequential_unroll() == 1  # the CPU's
    plain = run()
    monkeypatch.setattr(geometry, "sequential_unroll", lambda: 16)
    unrolled = run()
    for a, b in zip(plain, unrolled):
        np.testing.assert_array_equal(a, b)
    assert len(set(plain[0].tolist())) == 64 and plain[2].max() >= 2
    assert plain[-1].sum() > 0  # the build found pairs
