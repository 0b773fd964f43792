"""`python -m experiments.fold`, the main job: one small no-sleeve fold end to end with the
shipped checkpoints (files and metrics), and bad input refused with a message that names
the problem (exit status 2) before anything is simulated."""

from __future__ import annotations

import json
import os

import pytest

from experiments import fold
from mfjax import metrics


@pytest.fixture(scope="module")
def small_fold(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("fold"))
    rc = fold.main(["--category", "no-sleeve", "--instruction", "fold the vest from the bottom up",
                    "--resolution", "300", "--out", out])
    return rc, out


def test_fold_writes_the_gif_the_png_and_the_metrics(small_fold):
    rc, out = small_fold
    assert rc == 0
    for name in ("fold.gif", "final.png", "metrics.json", "config.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert m["task_ids"] == ["no-sleeve/bottom-up"]
    assert 0.0 < m["rectangularity"] <= 1.0 and 0.0 < m["area_ratio"] < 1.5
    assert 0.0 <= m["iou"] <= 1.0
    t = metrics.SUCCESS_THRESHOLDS["no-sleeve"]
    assert m["thresholds"] == t
    assert m["success"] == (m["rectangularity"] >= t["min_rectangularity"]
                            and m["area_ratio"] <= t["max_area_ratio"])
    assert len(m["plans_per_stage"]) == 1
    assert len(m["grasp_rounds_per_stage"]) == 1 and m["grasp_rounds_per_stage"][0] >= 1
    # The main job folds with the shipped loop, evaluate's main row.
    from experiments import evaluate
    from mfjax.control.closed_loop import LoopConfig
    loop = json.load(open(os.path.join(out, "config.json")))["loop"]
    main = LoopConfig(**evaluate.ABLATIONS[evaluate.MAIN])
    for key in ("mode", "replan_frames", "max_replans", "replan_tolerance", "observe"):
        assert loop[key] == getattr(main, key), key


@pytest.mark.parametrize("argv, message", [
    (["--category", "socks"], "unknown category 'socks'"),
    ([], "give --category"),
    (["--category", "pants", "--mesh", "/nonexistent/shirt.obj"], "cannot use the garment"),
    (["--category", "pants", "--instruction", "fold the left sleeve over the chest"], "sleeve"),
    (["--category", "pants", "--replan-frames", "0"], "--replan-frames: replan_frames must be"),
    (["--category", "pants", "--replan-frames", "25"], "replan_frames must be in 1..20"),
    (["--category", "pants", "--replan-tolerance", "-0.1"], "--replan-tolerance: replan_tolerance must be"),
    (["--category", "pants", "--regrasp-length", "-0.5"], "--regrasp-length: LoopConfig.regrasp_length must be"),
    (["--category", "pants", "--replan-tolerance", "0.05", "--mode", "open_loop"],
     '--replan-tolerance: replan_tolerance needs mode="full"'),
    (["--category", "pants", "--replan-tolerance", "1000", "--observe", "camera"],
     '--replan-tolerance: replan_tolerance needs mode="full", observe="vertices"'),
])
def test_bad_input_is_refused_with_a_message(argv, message, tmp_path, capsys):
    if "--instruction" not in argv:
        argv = argv + ["--instruction", "fold it in half"]
    rc = fold.main(argv + ["--out", str(tmp_path / "out")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "metrics.json").exists()
