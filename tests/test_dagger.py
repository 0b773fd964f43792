"""DAgger-style relabelling (`mfjax.dataset.dagger`, `experiments.gen_dagger`): the closed
loop folds a pair of pants' leg (small random-weight models), the oracle folds bottom-up
from where the loop left it. Checked against the loop run on its own, the oracle's plan
rule, and the dataset reader."""

import numpy as np
import pytest

from loop_models import LOOP, moving_planner
from mfjax import metrics
from mfjax.control import episode
from mfjax.dataset import TrajectoryDataset, dagger
from mfjax.dataset.writer import ShardWriter
from mfjax.folding.plans import BOTTOM_BAND
from mfjax.garments import sample_garments
from mfjax.language import all_phrasings


class HashEncoder:
    """8-d text vectors for the tiny CVAE (its text_dim), a fixed function of the text."""

    def encode(self, texts):
        out = []
        for t in texts:
            rng = np.random.default_rng(sum(map(ord, t)))
            out.append(rng.normal(size=8).astype(np.float32))
        return np.stack(out)


@pytest.fixture(scope="module")
def setup():
    planner = moving_planner(advance=0.2, lift=0.1)
    garments = sample_garments(5, "pants", 2, resolution=200)
    rel = dagger.relabel_stage(planner, garments, 1, seed=3, config=LOOP, encoder=HashEncoder(),
                               round_to=None)
    return planner, garments, rel


def test_the_oracle_starts_where_the_loop_left_the_garment(setup):
    planner, garments, rel = setup
    assert rel["task_ids"] == ["pants/left", "pants/bottom-up"] and rel["task_id"] == "pants/bottom-up"
    # The loop alone, same seed: its final state is the relabelled stage's start.
    lead = episode.stages_from_tasks(["pants/left"], HashEncoder())
    alone = episode.run_closed_loop(planner, garments, lead, seed=3, config=LOOP)
    for b, g in enumerate(garments):
        v = g.num_vertices
        np.testing.assert_array_equal(rel["start"][b, :v], alone["final"][b, :v])
        # Frame 0 is that state after the start's collision separation (sub-millimetre).
        assert np.abs(rel["frames"][b, 0, :v] - alone["final"][b, :v]).max() < 2e-3
        assert np.abs(alone["final"][b, :v] - g.vertices).max() > 1e-2  # the loop moved it


def test_the_oracle_grasps_the_current_bottom_edge(setup):
    _, garments, rel = setup
    for b, g in enumerate(garments):
        x0 = rel["frames"][b, 0, :g.num_vertices]
        assert rel["active"][b].all()
        grasp = rel["grasp_paths"][b, :, 0]  # [2, 3], the gripper at the stage's start
        # Both grasps at the bottom of the state the loop left (not of the rest shape).
        assert np.all(grasp[:, 1] <= x0[:, 1].min() + BOTTOM_BAND + 1e-6)
        ids = rel["grasp_vertex_ids"][b]
        assert (ids >= 0).any(axis=1).all()
        # And the fold moves them up past the middle of that state.
        end = rel["grasp_paths"][b, :, -1]
        assert np.all(end[:, 1] > 0.5 * (x0[:, 1].min() + x0[:, 1].max()) - 0.02)


def test_records_read_back_and_keep_only_finished_folds(setup, tmp_path):
    planner, garments, rel = setup
    ids = dagger.garment_ids("pants", 3, len(garments))
    n = planner.cvae_config.num_points
    kept, stats = dagger.stage_records(garments, rel, 3, n, ids)
    every, _ = dagger.stage_records(garments, rel, 3, n, ids, keep_failed=True)
    ok = [bool(metrics.success("pants", g.vertices, rel["final"][b, :g.num_vertices]))
          for b, g in enumerate(garments)]
    assert stats["success"] == sum(ok) and len(kept) == sum(ok) and len(every) == len(garments)
    assert stats["dropped_failed"] == len(garments) - sum(ok)
    w = ShardWriter(str(tmp_path), {"kind": "dagger-test", "seed": 3})
    w.write(0, every)
    w.finalize(1)
    ds = TrajectoryDataset(str(tmp_path), split="all")
    assert len(ds) == len(garments)
    phrasings = set(all_phrasings("pants/bottom-up", "seen"))
    for b, g in enumerate(garments):
        r = ds.get(b)
        assert r["task_id"] == "pants/bottom-up" and int(r["stage"]) == 1
        assert r["text"] in phrasings
        assert int(r["garment_id"]) == ids[b] and bool(r["success"]) == ok[b]
        np.testing.assert_array_equal(r["trajectory"], rel["frames"][b][:, r["vertex_ids"]])
        assert r["vertex_ids"].shape == (n,) and r["vertex_ids"].max() < g.num_vertices
    # Garment ids stay clear of the generator's and of other seeds'.
    assert ids.min() >= dagger.DAGGER_ID_BASE
    assert not set(ids) & set(dagger.garment_ids("pants", 4, len(garments)))
    with pytest.raises(ValueError, match="seed must be"):
        dagger.garment_ids("pants", dagger.MAX_SEEDS, 1)


def test_bad_input_is_refused(setup):
    planner, garments, _ = setup
    with pytest.raises(ValueError, match="stage must be in 1..1"):
        dagger.relabel_stage(planner, garments, 0, seed=0, config=LOOP, encoder=HashEncoder())
    tops = sample_garments(0, "no-sleeve", 1, resolution=200)
    with pytest.raises(ValueError, match="share a category"):
        dagger.relabel_stage(planner, list(garments) + tops, 1, seed=0, config=LOOP,
                             encoder=HashEncoder())
    from experiments import gen_dagger
    with pytest.raises(SystemExit, match="unknown --category"):
        gen_dagger.main(["--out", "/nonexistent", "--category", "skirt"])
    with pytest.raises(SystemExit, match="--stage must be in"):
        gen_dagger.main(["--out", "/nonexistent", "--category", "no-sleeve"])


def test_the_default_loop_is_the_shipped_one(setup, monkeypatch):
    """Without `config`, the loop whose states are relabelled is `experiments.fold`'s
    (LoopConfig with the shipped fields), not LoopConfig's defaults. The loop call is
    intercepted once it has been handed its config (the full loop is too slow to compile
    here)."""
    from mfjax.control import cli
    from mfjax.control.closed_loop import LoopConfig
    planner, garments, _ = setup
    seen = {}

    class Handed(Exception):
        pass

    def intercept(*args, config=None, **kw):
        seen["config"] = config
        raise Handed

    monkeypatch.setattr(episode, "run_closed_loop", intercept)
    with pytest.raises(Handed):
        dagger.relabel_stage(planner, garments, 1, seed=0, encoder=HashEncoder())
    assert seen["config"] == LoopConfig(**cli.shipped_loop_fields())
    assert seen["config"] != LoopConfig()
