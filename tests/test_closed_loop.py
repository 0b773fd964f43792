"""Closed loop mechanics with small random-weight models (the shipped models are tested
by the evaluation tests): shapes, finiteness, grasps, batching; the start-positions path,
the per-stage execution-vs-ground-truth errors (`episode.execute_stages`) and pinching
the stack. The loop's switches are in tests/test_closed_loop_switches.py."""

import jax
import numpy as np
import pytest

from loop_models import LOOP, N, garments, planner, stages  # noqa: F401 (module fixtures)
from mfjax import sim
from mfjax.control import episode
from mfjax.folding import FoldTiming
from mfjax.models import trajectory_cvae


@pytest.fixture(scope="module")
def batch_run(planner, garments, stages):
    return episode.run_closed_loop(planner, garments, stages, seed=0, config=LOOP)


def test_shapes_and_finiteness(batch_run, garments):
    frames = batch_run["frames"]
    per_stage = LOOP.max_replans * LOOP.replan_frames + LOOP.settle_frames
    assert frames.shape[:2] == (len(garments), per_stage)
    for b, g in enumerate(garments):
        assert np.all(np.isfinite(frames[b, :, : g.num_vertices]))
        assert not int(batch_run["error_bits"][b]) & sim.NONFINITE
    tr = batch_run["trace"]
    assert tr.contacts.shape == (len(garments), 1, LOOP.max_replans, 2, 3)
    assert np.all(tr.plans_used >= 1) and np.all(tr.plans_used <= LOOP.max_replans)
    np.testing.assert_array_equal(tr.rounds_used, 1)  # one grasp round without regrasps


@pytest.fixture(scope="module")
def separated_start(garments):
    """float32 [B, V_cap, 3]: the garments as the loop starts them (layers separated)."""
    model, _ = sim.build_batch(list(garments), sim.SimParams())
    return np.asarray(jax.vmap(lambda m: sim.init(
        m, separate_iterations=episode.SEPARATE_ITERATIONS))(model).positions)


def test_contacts_lie_on_the_garment(batch_run, garments, separated_start):
    tr = batch_run["trace"]
    start = separated_start
    for b, g in enumerate(garments):
        assert tr.contact_valid[b, 0, 0].any(), "no contact chosen for a moving plan"
        c = tr.contacts[b, 0, 0][tr.contact_valid[b, 0, 0]]
        # The first plan observes the initial state (layers separated) at fixed vertex ids.
        obs = start[b][episode.observation_ids(g.num_vertices, N, b)]
        d = np.min(np.linalg.norm(obs[None] - c[:, None], axis=-1), axis=1)
        assert np.all(d < 1e-4), d  # contacts are observed points
        # Two-gripper stage, first grasp restricted to the lower half of the garment.
        lo = 0.5 * (g.vertices[:, 1].min() + g.vertices[:, 1].max())
        assert np.all(c[:, 1] <= lo + 0.02)  # the observed cloud's own middle


def test_batch_equals_single(planner, garments, stages, batch_run):
    # Garment 0 folded alone equals garment 0 inside the padded batch of two.
    alone = episode.run_closed_loop(planner, garments[:1], stages, seed=0, config=LOOP)
    v = garments[0].num_vertices
    np.testing.assert_allclose(alone["final"][0, :v], batch_run["final"][0, :v], atol=2e-4)
    # evaluate's padded batches: capacities rounded up (here to 64) and the batch filled
    # with a repeat of the garment; the real row folds as alone.
    pad = episode.run_closed_loop(planner, [garments[0]] * 2, stages, seed=0, config=LOOP,
                                  round_to=64)
    assert pad["final"].shape[1] % 64 == 0 and pad["final"].shape[1] >= v
    np.testing.assert_allclose(pad["final"][0, :v], alone["final"][0, :v], atol=2e-4)



def test_regrasps_grasp_again_only_while_the_plan_still_moves(planner, garments, stages,
                                                             batch_run):
    """LoopConfig.regrasps=1 on the batch of two, against the one-round loop (batch_run).
    The moving planner's plan moves the cloud's farthest point 0.2 x its radius, so from
    the state after the first round's settle garment b's check plans 0.2 * r_b metres.
    A threshold above both: no second round (the stage is the one-round loop's, then its
    final state held); below both: both grasp again and fold further; between them: only
    the garment whose plan passes it does, and the other stays as the one-round loop
    left it (the batched while_loop freezes it). One compilation for the three (the
    threshold is an input)."""
    per = LOOP.frames_per_stage
    cfg = LOOP.replace(regrasps=1, regrasp_length=0.0)  # the metres threshold alone
    assert cfg.frames_per_stage == 2 * per
    radius = []
    for b, g in enumerate(garments):
        obs = batch_run["frames"][b, per - 1][episode.observation_ids(g.num_vertices, N, b)]
        radius.append(np.max(np.linalg.norm(obs - obs.mean(0), axis=-1)))
    motion = 0.2 * np.asarray(radius)
    assert abs(motion[0] - motion[1]) > 2e-3, motion  # the two garments are told apart
    big = int(np.argmax(motion))
    runs = {name: episode.run_closed_loop(planner, garments, stages, seed=0,
                                          config=cfg.replace(regrasp_motion=float(thr)))
            for name, thr in (("none", 10 * motion.max()), ("both", 0.1 * motion.min()),
                              ("one", motion.mean()))}
    fn = episode._loop_fn(tuple(stages.grippers), episode._program_config(cfg))
    assert fn._cache_size() == 1
    plans = batch_run["trace"].plans_used[:, 0]
    assert np.isnan(batch_run["trace"].check_motion).all()  # no check without regrasps

    def check_motion(points):
        tr = trajectory_cvae.sample_trajectory(planner.cvae_params, planner.cvae_config,
                                               jax.numpy.asarray(points),
                                               jax.numpy.asarray(stages.embeddings[0]),
                                               jax.random.PRNGKey(0), z_scale=0.0)
        return float(np.max(np.linalg.norm(np.asarray(tr[-1] - tr[0]), axis=-1)))
    for name, out in runs.items():
        tr = out["trace"]
        assert out["frames"].shape[1] == 2 * per
        assert tr.contacts.shape[2] == 2 * LOOP.max_replans
        for b, g in enumerate(garments):
            v = g.num_vertices
            again = name == "both" or (name == "one" and b == big)
            fr = out["frames"][b, :, :v]
            # The first round is the one-round loop's.
            np.testing.assert_allclose(fr[:per], batch_run["frames"][b, :, :v], atol=2e-4)
            second = tr.contact_valid[b, 0, LOOP.max_replans]
            # LoopTrace.check_motion: the check after the stage's last round, a fresh z = 0
            # plan's farthest motion from what the loop then observed (recomputed here
            # outside the loop's while_loop; under vmap the frozen garment keeps its own).
            seen = fr[(2 if again else 1) * per - 1][episode.observation_ids(v, N, b)]
            np.testing.assert_allclose(tr.check_motion[b, 0], check_motion(seen), rtol=1e-3,
                                       atol=1e-5)
            if not again:
                np.testing.assert_array_equal(fr[per:], np.broadcast_to(fr[per - 1], fr[per:].shape))
                assert tr.plans_used[b, 0] == plans[b] and not second.any(), name
                assert tr.rounds_used[b, 0] == 1, name
                continue
            # A fresh grasp on what the second round observes, and more of the fold.
            assert second.any() and tr.plans_used[b, 0] > plans[b], name
            assert tr.rounds_used[b, 0] == 2, name
            obs = fr[per - 1][episode.observation_ids(g.num_vertices, N, b)]
            c = tr.contacts[b, 0, LOOP.max_replans][second]
            assert np.min(np.linalg.norm(obs[None] - c[:, None], axis=-1), axis=1).max() < 1e-4
            assert np.all(np.isfinite(fr))
            assert np.abs(fr[-1] - fr[per - 1]).max() > 1e-2, name
    # regrasp_length: the threshold is also at most that fraction of the garment's length
    # (the y extent of its first observation). With the metres threshold far above both
    # motions, a fraction under both garments' motion / length grasps both again (as
    # "both"), one over both leaves both done (as "none"); one compilation for the two.
    start = np.asarray(episode.start_batch(garments)[1].positions)
    length = np.array([np.ptp(start[b][episode.observation_ids(g.num_vertices, N, b)][:, 1])
                       for b, g in enumerate(garments)])
    ratio = motion / length
    for frac, same_as in ((0.1 * ratio.min(), "both"), (10 * ratio.max(), "none")):
        out = episode.run_closed_loop(planner, garments, stages, seed=0, config=cfg.replace(
            regrasp_motion=float(10 * motion.max()), regrasp_length=float(frac)))
        np.testing.assert_array_equal(out["trace"].rounds_used, runs[same_as]["trace"].rounds_used)
        np.testing.assert_allclose(out["final"], runs[same_as]["final"], atol=2e-4)
    fn = episode._loop_fn(tuple(stages.grippers),
                          episode._program_config(cfg.replace(regrasp_length=0.5)))
    assert fn._cache_size() == 1
    for bad in (dict(regrasps=-1), dict(regrasps=1, regrasp_motion=0.0),
                dict(regrasps=1, regrasp_length=-0.1), dict(regrasps=1, mode="open_loop")):
        with pytest.raises(ValueError, match="regrasp"):
            LOOP.replace(**bad).validate()

# --------------------------------------------- start positions, per-stage execution

def test_start_positions_reproduce_the_default(planner, garments, stages, batch_run):
    # The rest shape given explicitly (one array per garment) is the default start.
    # (rows past a garment's vertices, e.g. another batch's padding, are ignored)
    padded = [np.concatenate([g.vertices, np.full((40, 3), np.nan, np.float32)]) for g in garments]
    out = episode.run_closed_loop(planner, garments, stages, seed=0, config=LOOP,
                                  start_positions=padded)
    for b, g in enumerate(garments):
        v = g.num_vertices
        np.testing.assert_allclose(out["frames"][b, :, :v], batch_run["frames"][b, :, :v], atol=1e-5)
    # A start moved 5 cm along x folds the same way 5 cm along x (the physics, the plan
    # of a centred cloud and the contacts are translation invariant): the start is used.
    shift = np.array([0.05, 0.0, 0.0], np.float32)
    moved = episode.run_closed_loop(planner, garments, stages, seed=0, config=LOOP,
                                    start_positions=[g.vertices + shift for g in garments])
    for b, g in enumerate(garments):
        v = g.num_vertices
        np.testing.assert_allclose(moved["frames"][b, :, :v] - shift, batch_run["frames"][b, :, :v],
                                   atol=1e-3)
    with pytest.raises(ValueError, match="2 garments"):
        episode.run_closed_loop(planner, garments, stages, config=LOOP,
                                start_positions=[garments[0].vertices])
    bad = [g.vertices.copy() for g in garments]
    bad[1][3, 2] = np.nan
    with pytest.raises(ValueError, match="not all finite"):
        episode.run_closed_loop(planner, garments, stages, config=LOOP, start_positions=bad)


# Ground truth on a finer time grid than the loop's: a frame is 1 simulator step (the
# loop's frames are LOOP.steps_per_frame = 2), so frame 10 is the loop's frame 5.
FINE = FoldTiming(frames=20, move_frames=14, steps_per_frame=1)


def _truth_from_loop(garments, loop_frames):
    """An 'oracle' whose stage is the loop's own fold from rest: frame f = the loop at step
    f (interpolated between its frames, held after its last)."""
    model, _ = sim.build_batch(list(garments), sim.SimParams())
    rest = np.asarray(model.rest_positions)
    steps = LOOP.frames_per_stage * LOOP.steps_per_frame
    grid = np.concatenate([rest[:, None], loop_frames], axis=1)  # loop frames 0..T
    frames = []
    for f in range(FINE.frames + 1):
        u = min(f * FINE.steps_per_frame, steps) / LOOP.steps_per_frame
        a = int(u)
        frames.append(grid[:, a] if a == u else 0.5 * (grid[:, a] + grid[:, a + 1]))
    return {"stage_frames": [np.stack(frames, axis=1)], "task_ids": ["short-sleeve/bottom-up"],
            "timing": FINE}


@pytest.fixture(scope="module")
def perfect(planner, garments, stages, batch_run):
    oracle = _truth_from_loop(garments, batch_run["frames"])
    (res,) = episode.execute_stages(planner, garments, stages, seed=0, config=LOOP, oracle=oracle)
    return oracle, res


def test_perfect_execution_has_zero_error(perfect, garments):
    oracle, res = perfect
    gt = oracle["stage_frames"][0]
    for b in range(len(garments)):
        ids = res.point_ids[b]
        np.testing.assert_array_equal(ids, episode.observation_ids(garments[b].num_vertices, N, b))
        np.testing.assert_allclose(res.truth[b], gt[b][[0, 10, 20]][:, ids], atol=0)
    m = res.metrics
    assert np.all(m["still_l2_final"] > 5e-3)  # the cloth moved (1.5 and 3.4 cm measured)
    assert np.all(m["exec_l2_frame10"] < 1e-4) and np.all(m["exec_l2_final"] < 1e-4)
    assert np.all(m["exec_chamfer_final"] < 1e-4)
    assert np.all(m["plan_l2_frame20"] > 1e-3)  # the plan is not the truth


def test_stage_errors_equal_numpy(perfect, garments):
    from scipy.spatial import cKDTree
    _, res = perfect

    def chamfer(a, b):
        return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())

    l2 = lambda a, b: np.sqrt(((a.astype(np.float64) - b) ** 2).sum(-1)).mean()
    for b in range(len(garments)):
        t, e, p = res.truth[b], res.executed[b], res.plan[b]
        want = {"plan_l2_frame10": l2(p[0], t[1]), "plan_l2_frame20": l2(p[1], t[2]),
                "plan_chamfer_final": chamfer(p[1], t[2]), "exec_l2_frame10": l2(e[0], t[1]),
                "exec_l2_final": l2(e[1], t[2]), "exec_chamfer_final": chamfer(e[1], t[2]),
                "still_l2_frame10": l2(t[0], t[1]), "still_l2_final": l2(t[0], t[2])}
        for k, v in want.items():
            np.testing.assert_allclose(res.metrics[k][b], v, rtol=1e-4, atol=2e-6, err_msg=k)
    # Errors of a moved execution: the truth shifted by 3 cm gives 3 cm.
    shifted = res.truth[:, 1:] + np.array([0.0, 0.03, 0.0], np.float32)
    m = episode.stage_errors(res.truth, shifted, shifted)
    np.testing.assert_allclose(m["exec_l2_frame10"], 0.03, rtol=1e-5)
    np.testing.assert_allclose(m["plan_l2_frame20"], 0.03, rtol=1e-5)


def test_recorded_plan_is_the_planners(perfect, garments, separated_start):
    # The moving planner offsets every point by the same normalised path: frame 10 by
    # (0, 0.1, 0.1) and frame 20 by (0, 0.2, 0) times the observed cloud's radius, from
    # the observation (the start with its layers separated).
    _, res = perfect
    for b in range(len(garments)):
        obs = separated_start[b][res.point_ids[b]]
        scale = np.max(np.linalg.norm(obs - obs.mean(0), axis=-1))
        for j, offset in enumerate([(0, 0.1, 0.1), (0, 0.2, 0)]):
            want = np.broadcast_to(np.multiply(offset, scale), obs.shape)
            np.testing.assert_allclose(res.plan[b, j] - obs, want, atol=2e-4)


def test_execute_stages_rejects_bad_input(planner, garments, stages, perfect):
    oracle, _ = perfect
    with pytest.raises(ValueError, match="vertices"):
        episode.execute_stages(planner, garments, stages, config=LOOP.replace(observe="camera"),
                               oracle=oracle)
    with pytest.raises(ValueError, match="oracle folded"):
        episode.execute_stages(planner, garments, stages, config=LOOP,
                               oracle={**oracle, "task_ids": ["short-sleeve/left"]})
    short = LOOP.replace(replan_frames=1, max_replans=1, settle_frames=0)
    with pytest.raises(ValueError, match="ends before frame 10"):
        episode.execute_stages(planner, garments, stages, config=short, oracle=oracle)


# ------------------------------------------------------------ pinching the stack

def test_pinch_points_equal_numpy():
    from mfjax.control.closed_loop import pinch_points
    from mfjax.folding.plans import STACK_RADIUS
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.0], (200, 3)),
                          rng.uniform([-0.05, -0.1, 0.01], [0.05, 0.1, 0.04], (100, 3))]).astype(np.float32)
    ids = rng.choice(len(pts), 16, replace=False)
    got = np.asarray(pinch_points(jax.numpy.asarray(pts), jax.numpy.asarray(pts[ids])))
    for k, i in enumerate(ids):
        near = np.linalg.norm(pts[:, :2] - pts[i, :2], axis=1) < STACK_RADIUS
        np.testing.assert_allclose(got[k, :2], pts[i, :2])
        np.testing.assert_allclose(got[k, 2], 0.5 * pts[near, 2].max(), atol=1e-7)


def test_a_pinch_holds_every_layer_of_a_stack():
    """The simulator's own grasp rule: closing at a top-layer point of a stack 3 cm high
    takes the top layer only; closing at its pinch point takes both layers."""
    from mfjax.control.closed_loop import pinch_points
    v, f = sim.grid_cloth(5, 5, 0.02)
    verts = np.concatenate([v, v + np.array([0, 0, 0.03], np.float32)])
    faces = np.concatenate([f, f + len(v)])
    model = sim.build_model(verts, faces, sim.SimParams())
    top = verts[len(v) + 12]  # the centre vertex of the upper sheet
    held = {}
    for name, at in (("point", top), ("pinch", np.asarray(pinch_points(
            jax.numpy.asarray(verts), jax.numpy.asarray(top[None])))[0])):
        ctrl = sim.Control(jax.numpy.asarray(np.stack([at, at + 1.0]))[None],
                           jax.numpy.asarray([[True, False]]))
        state, _ = sim.rollout(model, sim.init(model), ctrl)
        owner = np.asarray(state.grasp_owner)
        held[name] = (int((owner[:len(v)] == 0).sum()), int((owner[len(v):] == 0).sum()))
    assert held["point"][0] == 0 and held["point"][1] >= 1
    assert held["pinch"][0] >= 1 and held["pinch"][1] >= 1
