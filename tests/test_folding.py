"""Fold programs: plan geometry against analytic answers, and a real oracle fold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import metrics, sim
from mfjax.folding import (FoldTiming, arc_path, check_sequence, fold_sequence_host,
                           num_grippers, plan_stage, split_task_id)
from mfjax.folding.plans import _reflect_across_line
from mfjax.garments import sample_garments


def _kp(g):
    return {k: jnp.int32(v) for k, v in g.keypoints.items()}


def test_reflection_is_an_involution_and_fixes_the_line():
    key = jax.random.PRNGKey(0)
    p = jax.random.normal(key, (50, 3))
    a, b = jnp.array([0.1, -0.2, 0.0]), jnp.array([0.4, 0.5, 0.0])
    twice = _reflect_across_line(_reflect_across_line(p, a, b), a, b)
    np.testing.assert_allclose(twice, p, atol=1e-5)
    on_line = a + 0.3 * (b - a)
    np.testing.assert_allclose(_reflect_across_line(on_line, a, b), on_line, atol=1e-6)
    # Distances to the line are preserved, the side flips.
    d = (b - a)[:2] / jnp.linalg.norm((b - a)[:2])
    n = jnp.array([-d[1], d[0]])
    s0 = (p[:, :2] - a[:2]) @ n
    s1 = (_reflect_across_line(p, a, b)[:, :2] - a[:2]) @ n
    np.testing.assert_allclose(s1, -s0, atol=1e-5)


def test_arc_path_endpoints_lift_and_speed():
    start, end = jnp.array([0.0, -0.3, 0.005]), jnp.array([0.0, 0.3, 0.02])
    dt, steps, move = 1 / 60, 120, 84
    path = arc_path(start, end, steps, move, speed=0.5, lift_ratio=0.5, dt=dt)
    dist = 0.6
    np.testing.assert_allclose(path[-1], end, atol=1e-6)  # holds at the end
    np.testing.assert_allclose(path[0], start, atol=0.01)  # eased start: barely moved
    # Peak lift above the straight line = lift_ratio * horizontal distance (at s = 1/2).
    lift = path[:, 2] - (start[2] + (end[2] - start[2]) * (path[:, 1] - start[1]) / 0.6)
    assert abs(float(jnp.max(lift)) - 0.5 * dist) < 0.01
    # Duration dist / speed = 1.2 s = 72 steps <= move window: done by step 72.
    assert float(jnp.linalg.norm(path[72] - end)) < 1e-5
    assert float(jnp.linalg.norm(path[60] - end)) > 1e-3


@pytest.fixture(scope="module")
def tops():
    return sample_garments(3, "short-sleeve", 3, resolution=600)


def test_sleeve_plan_grasps_the_cuff_and_lands_on_the_torso(tops):
    for g in tops:
        x = jnp.asarray(g.vertices)
        for side in ("left", "right"):
            plan = plan_stage("short-sleeve", side, x, _kp(g))
            cuff = g.vertices[g.keypoints[f"{side}_cuff"]]
            hem = g.vertices[g.keypoints[f"{side}_hem"]]
            np.testing.assert_allclose(plan.grasp_points[0], cuff, atol=1e-6)
            np.testing.assert_allclose(plan.grasp_points[1], hem, atol=1e-6)
            assert bool(jnp.all(plan.active))
            # The hem corner is mirrored across a vertical line: same y, crosses the line.
            np.testing.assert_allclose(plan.targets[1, 1], hem[1], atol=1e-6)
            t = np.asarray(plan.targets[0])
            la, ra = g.vertices[g.keypoints["left_armpit"]], g.vertices[g.keypoints["right_armpit"]]
            assert la[0] < t[0] < ra[0], (side, t, la, ra)
            hem_y = g.vertices[g.keypoints["left_hem"]][1]
            top_y = g.vertices[g.keypoints["left_shoulder"]][1]
            assert hem_y < t[1] < top_y
            # The cuff crosses to the other side of its armpit-shoulder seam.
            assert (t[0] - la[0] if side == "left" else ra[0] - t[0]) > 0


def test_bottom_up_plan_reflects_the_bottom_edge_across_the_middle(tops):
    g = tops[0]
    x = jnp.asarray(g.vertices)
    plan = plan_stage("short-sleeve", "bottom-up", x, _kp(g))
    v = g.vertices
    y_lo, y_hi = v[:, 1].min(), v[:, 1].max()
    fold_y = 0.5 * (y_lo + y_hi)
    gp = np.asarray(plan.grasp_points)
    # Grasps on the bottom edge, near its two ends, left one first.
    assert np.all(gp[:, 1] < y_lo + 0.04)
    band = v[v[:, 1] < y_lo + 0.04]
    assert abs(gp[0, 0] - band[:, 0].min()) < 0.06 and abs(gp[1, 0] - band[:, 0].max()) < 0.06
    np.testing.assert_allclose(plan.targets[:, 1], 2 * fold_y - gp[:, 1], atol=1e-5)
    np.testing.assert_allclose(plan.targets[:, 0], gp[:, 0], atol=1e-6)
    assert bool(jnp.all(plan.active))
    # Padding vertices (vertex_mask False) are ignored.
    far = jnp.concatenate([x, jnp.array([[0.0, -5.0, 0.0]])])
    kp = _kp(g)
    masked = plan_stage("short-sleeve", "bottom-up", far, kp,
                        jnp.concatenate([jnp.ones(len(v), bool), jnp.zeros(1, bool)]))
    np.testing.assert_allclose(masked.grasp_points, plan.grasp_points, atol=1e-6)


def test_pants_leg_plan_mirrors_across_the_crotch():
    g = sample_garments(5, "pants", 1, resolution=600)[0]
    x = jnp.asarray(g.vertices)
    plan = plan_stage("pants", "left", x, _kp(g))
    cx = g.vertices[g.keypoints["crotch"]][0]
    src = g.vertices[[g.keypoints["left_cuff_outer"], g.keypoints["left_waist"]]]
    np.testing.assert_allclose(plan.targets[:, 0], 2 * cx - src[:, 0], atol=1e-5)
    np.testing.assert_allclose(plan.targets[:, 1], src[:, 1], atol=1e-6)


def test_stage_validation():
    assert num_grippers("short-sleeve", "left") == 2
    assert num_grippers("short-sleeve", "bottom-up") == 2
    assert num_grippers("pants", "left") == 2
    with pytest.raises(ValueError, match="no fold stage"):
        check_sequence("no-sleeve", ["left"])
    with pytest.raises(ValueError, match="repeats"):
        check_sequence("pants", ["left", "left"])
    with pytest.raises(ValueError, match="unknown garment category"):
        split_task_id("hat/left")
    with pytest.raises(ValueError, match="form"):
        split_task_id("short-sleeve")


@pytest.fixture(scope="module")
def folded_tank():
    g = sample_garments(11, "no-sleeve", 1, resolution=500)
    results, final, counts, bits = fold_sequence_host(g, ["bottom-up"])
    return g[0], results[0], final[0][: counts[0]], int(bits[0])


def test_oracle_bottom_up_fold_halves_the_garment(folded_tank):
    g, res, final, bits = folded_tank
    assert not bits & sim.NONFINITE, sim.describe_errors(bits)
    assert np.all(np.isfinite(final))
    ratio = metrics.area_ratio(g.vertices, final)
    assert 0.35 < ratio < 0.7, ratio
    # The moved (lower) half ends on top of the half it was folded onto.
    y0 = g.vertices[:, 1]
    fold_y = float(res.plan.grasp_points[0, 0, 1] + res.plan.targets[0, 0, 1]) / 2
    moved, stay = y0 < fold_y - 0.03, y0 > fold_y + 0.03
    assert final[moved, 2].mean() > final[stay, 2].mean() + 0.003
    # Record shapes: 21 frames, frame 0 = the initial state; grasp paths start at the grasp.
    assert res.frames.shape[1] == FoldTiming().frames + 1
    # (up to the few millimetres the layer separation at init moves them)
    np.testing.assert_allclose(res.frames[0, 0, : g.num_vertices], g.vertices, atol=0.01)
    np.testing.assert_allclose(res.grasp_paths[0, :, 0], res.plan.grasp_points[0], atol=1e-6)
    ids = res.grasp_vertex_ids[0]
    assert (ids[0] >= 0).sum() >= 1 and (ids[1] >= 0).sum() >= 1


# The oracle's own quality on small garments of every category, through the dataset
# generator's fold path (one compiled rollout for all stages): each default fold sequence
# must reach the success criterion of `mfjax.metrics` (thresholds unchanged).
ORACLE_SEED, ORACLE_RESOLUTION, ORACLE_GARMENTS = 0, 700, 1


_ORACLE_RUN = """
import json, sys
import numpy as np
from mfjax import metrics
from mfjax.folding import generate as gen
from mfjax.garments.garment import CATEGORIES
seed, resolution, n = (int(a) for a in sys.argv[1:4])
config = gen.GenConfig(garments={c: n for c in CATEGORIES}, resolution=resolution, batch=n,
                       variants="default", seed=seed, num_points=64)
folder = gen.ShardFolder(config)
out = {}
for spec in gen.plan_shards(config):
    prep = gen.prepare_shard(config, spec)
    (res,) = folder.fold([prep])
    out[spec.category] = [
        metrics.fold_metrics(spec.category, g.vertices, res.final[0][b, :g.num_vertices])
        for b, g in enumerate(prep.garments)]
plain = lambda v: (bool(v) if isinstance(v, (bool, np.bool_)) else
                   float(v) if isinstance(v, (int, float, np.number)) else v)
print(json.dumps({c: [{k: plain(v) for k, v in m.items()} for m in ms] for c, ms in out.items()}))
"""


@pytest.fixture(scope="module")
def oracle_metrics():
    """The folds run in a subprocess with the default build: they are execution-bound, and
    XLA's -O2 folds them in 34 s where the suite's fast-compile build (tests/conftest.py)
    takes 85 s, compilation included [2-core CPU]."""
    import json
    import os
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    args = [str(a) for a in (ORACLE_SEED, ORACLE_RESOLUTION, ORACLE_GARMENTS)]
    r = subprocess.run([sys.executable, "-c", _ORACLE_RUN, *args], cwd=root, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("category", ["no-sleeve", "short-sleeve", "long-sleeve", "pants"])
def test_oracle_folds_succeed_on_every_category(oracle_metrics, category):
    for m in oracle_metrics[category]:
        assert m["success"], (category, m)
