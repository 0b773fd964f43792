"""Closed loop mechanics with small random-weight models (the shipped models are tested
by the evaluation tests): shapes, finiteness, grasps, batching, ablation switches."""

import jax
import numpy as np
import pytest

from loop_models import N, bottom_up_stage, moving_planner, two_tshirts
from mfjax import sim
from mfjax.control import episode
from mfjax.control.closed_loop import LoopConfig

LOOP = LoopConfig(replan_frames=3, max_replans=2, settle_frames=1, steps_per_frame=2,
                  num_samples=8)


@pytest.fixture(scope="module")
def planner():
    return moving_planner(advance=0.2, lift=0.1)


@pytest.fixture(scope="module")
def garments():
    return two_tshirts()


@pytest.fixture(scope="module")
def stages():
    # One two-gripper stage keeps compile time small.
    return bottom_up_stage()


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


def test_contacts_lie_on_the_garment(batch_run, garments):
    tr = batch_run["trace"]
    model, _ = sim.build_batch(list(garments), sim.SimParams())
    start = np.asarray(jax.vmap(lambda m: sim.init(
        m, separate_iterations=episode.SEPARATE_ITERATIONS))(model).positions)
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


@pytest.mark.parametrize("mode", ["no_contact", "open_loop", "next_step"])
def test_ablation_modes_run(planner, garments, stages, mode):
    cfg = LoopConfig(replan_frames=3, max_replans=2, settle_frames=1, steps_per_frame=2,
                     num_samples=8, mode=mode)
    out = episode.run_closed_loop(planner, garments[:1], stages, seed=0, config=cfg)
    assert np.all(np.isfinite(out["final"][0, : garments[0].num_vertices]))


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="mode"):
        LoopConfig(mode="teleport").validate()
    with pytest.raises(ValueError, match="replan_frames"):
        LoopConfig(replan_frames=0).validate()
