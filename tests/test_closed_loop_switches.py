"""The closed loop's switches with small random-weight models: grasp_stack, the ablation
modes of Table III, finish_plan, replan_tolerance and the config's refusals (one garment
per run; tests/test_closed_loop.py has the loop's mechanics)."""

import numpy as np
import pytest

from loop_models import LOOP, garments, moving_path, moving_planner, planner, stages  # noqa: F401 (module fixtures)
from mfjax.control import episode
from mfjax.control.closed_loop import PLACE_HEIGHT, LoopConfig
from mfjax.folding.plans import PLACE_RADIUS


@pytest.fixture(scope="module")
def alone(planner, garments, stages):
    """Garment 0 folded alone by the test loop (tests/test_closed_loop.py: as in a batch)."""
    return episode.run_closed_loop(planner, garments[:1], stages, seed=0, config=LOOP)


def test_grasp_stack_bottom_up_pinches_only_bottom_up_stages(planner, garments, stages, alone):
    """grasp_stack="bottom_up" folds a bottom-up stage as grasp_stack=True does and a side
    fold (same embedding and grippers) as grasp_stack=False does."""
    side = episode.StagePlan(["short-sleeve/left"], stages.embeddings, stages.grippers, [1.0])
    assert stages.lower_half == (True,) and side.lower_half == (False,)
    finals = {}
    runs = [("bottom", stages, True), ("bottom", stages, "bottom_up"), ("side", side, False),
            ("side", side, "bottom_up")]
    for name, plan, stack in runs:
        finals[name, stack] = episode.run_closed_loop(
            planner, garments[:1], plan, seed=0, config=LOOP.replace(grasp_stack=stack))["final"][0]
    v = garments[0].num_vertices
    assert all(np.all(np.isfinite(f[:v])) for f in finals.values())
    np.testing.assert_array_equal(finals["bottom", "bottom_up"], finals["bottom", True])
    np.testing.assert_array_equal(finals["side", "bottom_up"], finals["side", False])
    # Which stages pinch is an input of the compiled loop: True and "bottom_up" ran one
    # compilation.
    fn = episode._loop_fn(tuple(stages.grippers),
                          episode._program_config(LOOP.replace(grasp_stack="bottom_up")))
    assert fn._cache_size() == 1
    # The pinch changes the fold (`alone`: the bottom-up stage unpinched), so the
    # equalities above say something.
    assert np.abs(finals["bottom", True][:v] - alone["final"][0, :v]).max() > 1e-2
    with pytest.raises(ValueError, match="grasp_stack"):
        LOOP.replace(grasp_stack="all").validate()


@pytest.mark.parametrize("mode", ["no_contact", "open_loop", "next_step", "primary_motion"])
def test_ablation_modes_run(planner, garments, stages, mode):
    switch = {"mode": mode}
    if mode == "primary_motion":  # the other side of the switch from the default
        switch = {"contact_primary_motion": 0.0 if LoopConfig().contact_primary_motion else 0.5}
    cfg = LOOP.replace(**switch)
    out = episode.run_closed_loop(planner, garments[:1], stages, seed=0, config=cfg)
    assert np.all(np.isfinite(out["final"][0, : garments[0].num_vertices]))


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="mode"):
        LoopConfig(mode="teleport").validate()
    with pytest.raises(ValueError, match="replan_frames"):
        LoopConfig(replan_frames=0).validate()
    with pytest.raises(ValueError, match="contact_primary_motion"):
        LoopConfig(contact_primary_motion=1.0).validate()


def test_finish_plan_carries_the_last_plan_to_its_end(planner, garments, stages):
    """Two plans of k = 3 frames. The moving planner's path from an observation is
    (0, 0.2 u, 0.1 sin(pi u)) times the cloud's radius at frame f = 20 u. The second plan
    keeps the held grasp and follows its path exactly (the contact direction turns only
    the first), so with finish_plan the held points end that plan at its frame 20 rather
    than its frame k: their displacement differs by the path from u = k / 20 to 1."""
    k = LOOP.replan_frames
    runs = {f: episode.run_closed_loop(planner, garments[:1], stages, seed=0,
                                       config=LOOP.replace(finish_plan=f)) for f in (False, True)}
    fr = {f: r["frames"][0] for f, r in runs.items()}
    np.testing.assert_array_equal(fr[True][:k], fr[False][:k])  # the first plan alike
    ids = runs[False]["point_ids"][0]
    obs = fr[False][k - 1][ids]  # what the second plan observes
    path = lambda u: moving_path(obs, u)
    tr = runs[False]["trace"]
    held = tr.contacts[0, 0, 1][tr.contact_valid[0, 0, 1]]
    assert len(held) > 0
    for c in held:
        v = ids[np.argmin(np.linalg.norm(obs - c, axis=-1))]
        gained = fr[True][2 * k - 1, v] - fr[False][2 * k - 1, v]
        np.testing.assert_allclose(gained, path(1.0) - path(k / 20), atol=2e-4)


def test_contact_direction_off_follows_the_planned_path(planner, garments, stages, alone):
    """With contact_direction=False the first segment's grippers follow the plan's path of
    their contacts (the moving planner's (0, 0.2 u, 0.1 sin(pi u)) times the observed
    cloud's radius at frame f = 20 u) to its frame k; with it on (`alone`), the path's end
    is turned to the contact model's direction, so the grasped points end elsewhere. (A
    gripper grabs where it is at the end of its first step, 1 / steps_per_frame of the
    way to the first waypoint, so a held point trails its gripper by that much.)"""
    k = LOOP.replan_frames
    off = episode.run_closed_loop(planner, garments[:1], stages, seed=0,
                                  config=LOOP.replace(contact_direction=False))
    ids = off["point_ids"][0]
    tr = off["trace"]
    np.testing.assert_array_equal(tr.contacts[0, 0, 0], alone["trace"].contacts[0, 0, 0])
    grasped = tr.contacts[0, 0, 0][tr.contact_valid[0, 0, 0]]
    assert len(grasped) > 0
    model, state = episode.start_batch(garments[:1])
    obs = np.asarray(state.positions)[0][ids]  # the first observation (layers separated)
    path = lambda f: moving_path(obs, f / 20)
    want = path(k) - path(1) / LOOP.steps_per_frame
    for c in grasped:
        v = ids[np.argmin(np.linalg.norm(obs - c, axis=-1))]
        np.testing.assert_allclose(off["frames"][0, k - 1, v] - c, want, atol=2e-4)
        turned = alone["frames"][0, k - 1, v] - c
        assert np.linalg.norm(turned - want) > 1e-3, "the direction turned nothing"


def test_replan_tolerance_keeps_a_followed_plan_and_replans_a_left_one(planner, garments, stages,
                                                                      alone):
    """replan_tolerance: a tolerance no execution meets re-plans every segment, as the
    default loop does; one every execution meets keeps the stage's first plan while it
    has frames, as the open loop executes it (the moving planner plans motion throughout,
    so neither is judged done early)."""
    one = garments[:1]
    run = lambda cfg: episode.run_closed_loop(planner, one, stages, seed=0, config=cfg)
    v = one[0].num_vertices
    default = alone["final"][0, :v]
    always = run(LOOP.replace(replan_tolerance=1e-9))["final"][0, :v]
    np.testing.assert_allclose(always, default, atol=1e-5)
    never = run(LOOP.replace(replan_tolerance=1e3))["final"][0, :v]
    # The tolerance's value is an input of the compiled loop: both ran one compilation.
    fn = episode._loop_fn(tuple(stages.grippers),
                          episode._program_config(LOOP.replace(replan_tolerance=1e3)))
    assert fn._cache_size() == 1
    open_loop = run(LOOP.replace(mode="open_loop"))["final"][0, :v]
    np.testing.assert_allclose(never, open_loop, atol=1e-5)
    assert np.abs(open_loop - default).max() > 1e-3  # the two behaviours differ
    for bad in (dict(replan_tolerance=-0.1), dict(replan_tolerance=0.05, mode="open_loop"),
                dict(replan_tolerance=0.05, observe="camera"), dict(replan_tolerance=(0.1, -1.0)),
                dict(replan_tolerance=()), dict(replan_tolerance=[0.1])):
        with pytest.raises(ValueError, match="replan_tolerance"):
            LOOP.replace(**bad).validate()
    with pytest.raises(ValueError, match="2 per-stage values for 1 stages"):
        run(LOOP.replace(replan_tolerance=(1e3, 0.0)))


def test_per_stage_tolerances_go_to_their_stages(planner, garments, stages, alone):
    """replan_tolerance=(a, b): the first of two stages keeps its plan as the open loop
    does when a is huge and re-plans as the default loop does when a is tiny, whatever b
    is (a stage's first frames do not depend on the stages after it)."""
    one = garments[:1]
    two = episode.StagePlan(stages.task_ids * 2, np.concatenate([stages.embeddings] * 2),
                            stages.grippers * 2, stages.scores * 2)
    per = LOOP.frames_per_stage
    v = one[0].num_vertices
    open_loop = episode.run_closed_loop(planner, one, stages, seed=0,
                                        config=LOOP.replace(mode="open_loop"))["frames"][0, :, :v]
    for tol, want in (((1e-9, 1e3), alone["frames"][0, :, :v]), ((1e3, 1e-9), open_loop)):
        out = episode.run_closed_loop(planner, one, two, seed=0,
                                      config=LOOP.replace(replan_tolerance=tol))
        assert out["frames"].shape[1] == 2 * per
        np.testing.assert_allclose(out["frames"][0, :per, :v], want, atol=1e-5, err_msg=str(tol))
        assert np.all(np.isfinite(out["frames"][0, per:, :v]))


def _arc_retimed(path: np.ndarray, when: float) -> np.ndarray:
    """Brute force: the polyline through path [M+1, 3] at the point a fraction
    when / M of its length along it (dense sampling, not uniform_pace's interpolation)."""
    m = len(path) - 1
    fine = np.concatenate([np.linspace(path[i], path[i + 1], 2001)[:-1] for i in range(m)]
                          + [path[-1:]])
    run = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=-1))])
    return fine[np.argmin(np.abs(run - run[-1] * when / m))]


def test_uniform_pace_keeps_paths_and_ends_and_evens_the_timing():
    from mfjax.control.closed_loop import uniform_pace
    m = 20
    f = np.arange(m + 1)
    front = np.zeros((m + 1, 4, 3), np.float32)
    front[:, :, 0] = np.minimum(f / 5.0, 1.0)[:, None]  # 1 m in 5 frames, then still
    out = np.asarray(uniform_pace(front))
    np.testing.assert_allclose(out[:, 0, 0], f / m, atol=1e-4)  # 5 cm a frame
    np.testing.assert_allclose(out[[0, -1]], front[[0, -1]], atol=1e-6)
    even = np.zeros((m + 1, 2, 3), np.float32)
    even[:, 0, 1] = 0.03 * f
    even[:, 1, 2] = -0.01 * f
    np.testing.assert_allclose(uniform_pace(even), even, atol=1e-5)  # already even
    still = np.ones((m + 1, 3, 3), np.float32)
    np.testing.assert_allclose(uniform_pace(still), still)  # a plan that holds still
    bent = np.stack([f / m, np.sin(np.pi * f / m), 0 * f], -1)[:, None].astype(np.float32)
    got = np.asarray(uniform_pace(bent))[:, 0]
    for j in (3, 10, 17):
        np.testing.assert_allclose(got[j], _arc_retimed(bent[:, 0], j), atol=3e-3)


def test_uniform_pace_in_the_loop_executes_the_retimed_path(planner, garments, stages):
    """With uniform_pace (and contact_direction off, so the path is the plan's) the first
    segment's grasped points follow the moving planner's path re-timed to an even pace:
    at frame k they are where that path is a fraction k / 20 of its length along (minus
    the first step's trail, as in the test above)."""
    k = LOOP.replan_frames
    out = episode.run_closed_loop(planner, garments[:1], stages, seed=0,
                                  config=LOOP.replace(contact_direction=False, uniform_pace=True))
    ids = out["point_ids"][0]
    tr = out["trace"]
    grasped = tr.contacts[0, 0, 0][tr.contact_valid[0, 0, 0]]
    assert len(grasped) > 0
    model, state = episode.start_batch(garments[:1])
    obs = np.asarray(state.positions)[0][ids]
    path = moving_path(obs, np.arange(21) / 20)
    want = _arc_retimed(path, k) - _arc_retimed(path, 1) / LOOP.steps_per_frame
    plain = path[k] - path[1] / LOOP.steps_per_frame
    assert np.linalg.norm(want - plain) > 2e-3  # the re-timing moves that frame's target
    for c in grasped:
        v = ids[np.argmin(np.linalg.norm(obs - c, axis=-1))]
        np.testing.assert_allclose(out["frames"][0, k - 1, v] - c, want, atol=5e-4)


def test_place_frames_lower_the_grasps_onto_the_stack_before_the_release(garments, stages):
    """place_frames=2, with a plan that ends 0.1 (normalised) above where it began: the
    round's moves are the loop's without placing; then each grasped point comes down, its
    xy kept, linearly over the two frames, to PLACE_HEIGHT above the highest point of the
    round's first cloud within PLACE_RADIUS of its xy (or stays, if already lower); then
    the release and the settle."""
    k = 2
    # (a short advance keeps the grasps within PLACE_RADIUS of the test's sparse cloud,
    # so that some grasp comes down onto cloth, not the table)
    high = moving_planner(advance=0.1, lift=0.1, rise=0.1)
    cfg = LOOP.replace(place_frames=k, contact_direction=False)
    assert cfg.frames_per_stage == LOOP.frames_per_stage + k
    out = episode.run_closed_loop(high, garments[:1], stages, seed=0, config=cfg)
    plain = episode.run_closed_loop(high, garments[:1], stages, seed=0,
                                    config=cfg.replace(place_frames=0))
    P = LOOP.max_replans * LOOP.replan_frames
    np.testing.assert_allclose(out["frames"][0, :P], plain["frames"][0, :P], atol=2e-4)
    ids = out["point_ids"][0]
    tr = out["trace"]
    _, state = episode.start_batch(garments[:1])
    under = np.asarray(state.positions)[0][ids]
    grasped = tr.contacts[0, 0, 0][tr.contact_valid[0, 0, 0]]
    assert len(grasped) > 0
    # A grasped point trails its gripper by the gripper's first step (it is grabbed at
    # the step's start): the plan's frame-1 motion / steps_per_frame (as in the test above).
    trail = moving_path(under, 1 / 20, advance=0.1, rise=0.1) / LOOP.steps_per_frame
    lowered = on_cloth = 0
    for c in grasped:
        v = ids[np.argmin(np.linalg.norm(under - c, axis=-1))]
        before = out["frames"][0, P - 1, v]
        grip = before + trail
        near = np.sum((under[:, :2] - grip[:2]) ** 2, axis=-1) < PLACE_RADIUS ** 2
        top = max(0.0, under[near, 2].max(initial=0.0))
        on_cloth += top > 0.0
        z = min(grip[2], top + PLACE_HEIGHT)
        for j in range(k):
            want = before + [0.0, 0.0, (j + 1) / k * (z - grip[2])]
            np.testing.assert_allclose(out["frames"][0, P + j, v], want, atol=5e-4)
        lowered += grip[2] - z > 5e-3
    assert lowered == len(grasped)  # the plan ends high: every grasp comes down
    assert on_cloth  # and some onto the cloth that lay there
    # Then released: the settle frames differ from a loop that released where it ended.
    assert np.abs(out["final"][0] - plain["final"][0]).max() > 1e-3
    # release_ease=0.5: the placing also takes back half of each grasp's horizontal
    # travel since it grasped (from the contact point; the gripper's first step trails).
    eased = episode.run_closed_loop(high, garments[:1], stages, seed=0,
                                    config=cfg.replace(release_ease=0.5))
    np.testing.assert_allclose(eased["frames"][0, :P], out["frames"][0, :P], atol=2e-4)
    for c in grasped:
        v = ids[np.argmin(np.linalg.norm(under - c, axis=-1))]
        before = eased["frames"][0, P - 1, v]
        grip = before + trail
        xy = grip[:2] - 0.5 * (grip[:2] - c[:2])
        assert np.linalg.norm(grip[:2] - xy) > 5e-3  # the ease moves it
        np.testing.assert_allclose(eased["frames"][0, P + k - 1, v, :2], before[:2] + xy - grip[:2],
                                   atol=5e-4)
    for bad in (dict(release_ease=0.2), dict(place_frames=2, release_ease=1.0)):
        with pytest.raises(ValueError, match="release_ease"):
            LoopConfig(**bad).validate()
    with pytest.raises(ValueError, match="place_frames"):
        LoopConfig(place_frames=2, robot="arm").validate()
    with pytest.raises(ValueError, match="place_frames"):
        LoopConfig(place_frames=-1).validate()


def test_target_inset_keeps_the_grasps_over_the_garment(garments, stages):
    """target_inset: every waypoint stays inside the xy box of the round's first cloud, the
    inset in from its edges. A planner that carries the grasps down (-y), past where the
    box ends when the inset puts its lower edge 2 cm above the lower grasp's reach: with
    it that grasp stops at the edge (less its first step's trail), neither grasp passes
    it, and their x is as without it."""
    down = moving_planner(advance=-0.2, lift=0.1)
    free_cfg = LOOP.replace(contact_direction=False)
    free = episode.run_closed_loop(down, garments[:1], stages, seed=0, config=free_cfg)
    P = LOOP.max_replans * LOOP.replan_frames
    ids = free["point_ids"][0]
    _, state = episode.start_batch(garments[:1])
    obs = np.asarray(state.positions)[0][ids]
    tr = free["trace"]
    grasped = tr.contacts[0, 0, 0][tr.contact_valid[0, 0, 0]]
    assert len(grasped) > 0
    verts = [ids[np.argmin(np.linalg.norm(obs - c, axis=-1))] for c in grasped]
    reach = min(free["frames"][0, P - 1, v, 1] for v in verts)
    lo_y = reach + 0.02
    inset = float(lo_y - obs[:, 1].min())
    assert 0.0 < inset < 0.5 * np.ptp(obs[:, 1])
    out = episode.run_closed_loop(down, garments[:1], stages, seed=0,
                                  config=free_cfg.replace(target_inset=inset))
    trail_y = moving_path(obs, 1 / 20, advance=-0.2)[1] / LOOP.steps_per_frame  # (in y)
    stopped = 0
    for v in verts:
        y = out["frames"][0, :P, v, 1]
        assert y.min() >= lo_y - 5e-4, (y.min(), lo_y)
        np.testing.assert_allclose(out["frames"][0, :P, v, 0], free["frames"][0, :P, v, 0], atol=5e-4)
        if free["frames"][0, P - 1, v, 1] < lo_y - 1e-2:  # it would have gone past
            np.testing.assert_allclose(y[-1], lo_y - trail_y, atol=1e-3)
            stopped += 1
    assert stopped  # the lower grasp did
    with pytest.raises(ValueError, match="target_inset"):
        LoopConfig(target_inset=-0.01).validate()
    with pytest.raises(ValueError, match="target_inset"):
        LoopConfig(target_inset=0.01, observe="camera").validate()
