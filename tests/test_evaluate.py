"""`python -m experiments.evaluate --quick` end to end, at the smallest size that still
fills every table of a quick run: one no-sleeve garment (one stage) at resolution 300,
the shipped checkpoints. Checks the files, the tables' internal consistency (a table's
rates are the means of its episodes; Table II reuses Table I's episode when the phrasing
matches the default plan) and that Table V's executed stage is nearer the ground truth
than the unmoved garment."""

from __future__ import annotations

import csv
import json
import os

import jax
import numpy as np
import pytest

from experiments import evaluate
from mfjax import metrics

CAT = "no-sleeve"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("evaluate"))
    rc = evaluate.main(["--quick", "--out", out, "--categories", CAT, "--garments", "1",
                        "--resolution", "300"])
    return rc, out


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_writes_every_table(quick_run):
    rc, out = quick_run
    assert rc == 0
    for name in ("tables.md", "table1.csv", "table3.csv", "table5.csv", "episodes.jsonl",
                 "final_states.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    text = open(os.path.join(out, "tables.md")).read()
    th = metrics.SUCCESS_THRESHOLDS[CAT]
    # Success rates are printed with the thresholds they were judged by.
    assert f"rect ≥ {th['min_rectangularity']}, area ≤ {th['max_area_ratio']}" in text
    for title in ("Table I", "Table III", "Table V"):
        assert title in text
    # The header names the main loop's fields beyond LoopConfig's defaults.
    assert "main loop (Tables I, II, IV, V) {'replan_tolerance': 1000.0}" in text


def test_tables_are_the_means_of_their_episodes(quick_run):
    _, out = quick_run
    eps = [json.loads(line) for line in open(os.path.join(out, "episodes.jsonl"))]
    t1 = {r["set"]: r for r in read_csv(os.path.join(out, "table1.csv"))}
    assert {"oracle (heuristic)", "held-out garments", "zero-shot oracle (heuristic)",
            "zero-shot (out-of-range shapes)"} <= set(t1)
    # The zero-shot rows: the oracle's fold of the same out-of-range shapes, and the loop's
    # IoU with it.
    zs = [e for e in eps if e["table"] == "I-zero-shot"]
    zs_oracle = [e for e in eps if e["table"] == "I-zero-shot-oracle"]
    assert len(zs) == len(zs_oracle) == 1 and zs[0]["garment"] == zs_oracle[0]["garment"]
    assert 0.0 <= zs[0]["iou"] <= 1.0
    assert float(t1["zero-shot (out-of-range shapes)"]["iou_with_oracle"]) == pytest.approx(zs[0]["iou"])
    for key in ("rectangularity", "area_ratio"):
        assert float(t1["zero-shot oracle (heuristic)"][key]) == pytest.approx(zs_oracle[0][key])
    held = [e for e in eps if e["table"] == "I-held-out"]
    assert len(held) == 1
    for key in ("rectangularity", "area_ratio", "success"):
        assert float(t1["held-out garments"][key]) == pytest.approx(
            np.mean([float(e[key]) for e in held]), abs=1e-9)
    e = held[0]
    assert 0.0 < e["rectangularity"] <= 1.0 and 0.0 < e["area_ratio"] < 1.5
    assert e["success"] == (e["rectangularity"] >= e["thresholds"]["min_rectangularity"]
                            and e["area_ratio"] <= e["thresholds"]["max_area_ratio"])
    assert 0.0 <= e["iou"] <= 1.0
    # One stage (no-sleeve): the area after it is the final state's.
    assert e["stage_area_ratio"] == pytest.approx([e["area_ratio"]], abs=1e-9)
    # (the default loop: up to max_replans plans in each of up to 1 + regrasps rounds)
    from mfjax.control.closed_loop import LoopConfig
    cfg = LoopConfig()
    assert len(e["grasp_rounds_per_stage"]) == 1
    assert 1 <= e["grasp_rounds_per_stage"][0] <= 1 + cfg.regrasps
    assert len(e["plans_per_stage"]) == 1
    assert 1 <= e["plans_per_stage"][0] <= cfg.max_replans * e["grasp_rounds_per_stage"][0]
    t3 = {r["method"] for r in read_csv(os.path.join(out, "table3.csv"))}
    assert t3 == {evaluate.MAIN, "Ours w/o closed loop"}
    t2_path = os.path.join(out, "table2.csv")
    if os.path.exists(t2_path):  # needs the sentence encoder
        for r in read_csv(t2_path):
            if int(r["matched_default_plan"]) == 1:
                assert float(r["rectangularity"]) == pytest.approx(e["rectangularity"])


def test_executed_stage_is_nearer_the_truth_than_the_still_garment(quick_run):
    _, out = quick_run
    (row,) = read_csv(os.path.join(out, "table5.csv"))
    assert row["stage"] == f"{CAT}/bottom-up" and int(row["n"]) == 1
    vals = {k: float(v) for k, v in row.items() if k.startswith(("plan_", "exec_", "still_"))}
    assert all(np.isfinite(v) and v >= 0 for v in vals.values()), vals
    # The bottom-up fold moves the lower half by ~0.3 m; a working loop ends far nearer,
    # and the plan's last frame is well nearer than a garment that does not move (one
    # garment: the shipped CVAE's plan here is 0.53x the still garment's error, though its
    # no-sleeve held-out L2 at frame 20 is 0.03 m seen / 0.09 m unseen against 0.06 / 0.13
    # before the fine-tune; a plan that ignores the instruction scores ~1x). The executed
    # fold is one chaotic cloth rollout: it scored 0.500x with jax 0.10.2 (session 12),
    # so the bound leaves room for floating-point drift between releases.
    assert vals["exec_l2_final"] < 0.6 * vals["still_l2_final"]
    assert vals["plan_l2_frame20"] < 0.65 * vals["still_l2_final"]


def test_bad_arguments_name_the_problem():
    with pytest.raises(SystemExit, match="unknown --categories"):
        evaluate.main(["--quick", "--out", "/tmp/unused", "--categories", "socks"])
    with pytest.raises(SystemExit, match="--garments must be >= 1"):
        evaluate.main(["--quick", "--out", "/tmp/unused", "--garments", "0"])


def test_stretch_kernel_flag_sets_the_simulators_pass():
    from mfjax.sim import stretch_kernel
    passes = lambda *flag: stretch_kernel.resolved(
        evaluate.sim_params(evaluate.parse_args(["--out", "/tmp/unused", *flag])))
    assert passes("--stretch-kernel", "xla") == "xla"
    assert passes("--stretch-kernel", "pallas") == "pallas"
    # auto: the fused kernel on a GPU only
    assert passes("--stretch-kernel", "auto") == ("pallas" if jax.default_backend() == "gpu" else "xla")
    assert passes() == "xla"  # the default: compilation, not the pass, bounds an evaluation
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--out", "/tmp/unused", "--stretch-kernel", "triton"])


def test_padded_batches_fill_the_last_batch_and_score_only_real_rows():
    import argparse
    args = argparse.Namespace(batch=4, pad_batches="on")
    got = list(evaluate.batches(list("abcdefghij"), args))
    assert [(s, "".join(c), n) for s, c, n in got] == [(0, "abcd", 4), (4, "efgh", 4), (8, "ijjj", 2)]
    assert evaluate.round_to(args) == 256
    frames = np.arange(2 * 3).reshape(2, 3)
    np.testing.assert_array_equal(evaluate.pad_rows(frames, 4), [[0, 1, 2], [3, 4, 5], [3, 4, 5], [3, 4, 5]])
    off = argparse.Namespace(batch=4, pad_batches="off")
    assert [len(c) for _, c, _ in evaluate.batches(list("abcdefghij"), off)] == [4, 4, 2]
    assert evaluate.round_to(off) is None
    # auto: padding only off the CPU (where padded rows cost compute).
    auto = argparse.Namespace(batch=4, pad_batches="auto")
    import jax
    assert evaluate.padded(auto) == (jax.default_backend() != "cpu")


def test_loop_switch_flags_map_to_the_loop_config():
    def switches(*flag):
        return evaluate.loop_switches(evaluate.parse_args(["--out", "/tmp/unused", *flag]))
    assert "grasp_stack" not in switches()  # LoopConfig's default stands
    assert switches("--grasp-stack")["grasp_stack"] is True
    assert switches("--grasp-stack", "off")["grasp_stack"] is False
    assert switches("--grasp-stack", "bottom_up")["grasp_stack"] == "bottom_up"
    with pytest.raises(SystemExit):
        switches("--grasp-stack", "sometimes")
    assert "replan_tolerance" not in switches()
    args = evaluate.parse_args(["--out", "/tmp/unused", "--replan-tolerance", "0.05"])
    assert evaluate.loop_switches(args)["replan_tolerance"] == 0.05
    # Only the full loop compares with a whole plan; the ablation rows keep their loops.
    assert "replan_tolerance" not in evaluate.loop_switches(args, "open_loop")
    with pytest.raises(SystemExit, match="replan_tolerance must be >= 0"):
        evaluate.main(["--out", "/tmp/unused", "--replan-tolerance", "-1"])
    # Grasp rounds: every row but the open loop's (a later round observes and plans again).
    assert "regrasps" not in switches()
    args = evaluate.parse_args(["--out", "/tmp/unused", "--regrasps", "0", "--regrasp-motion", "0.5"])
    assert evaluate.loop_switches(args, "no_contact") == {"regrasps": 0, "regrasp_motion": 0.5}
    assert "regrasps" not in evaluate.loop_switches(args, "open_loop")
    assert "regrasp_length" not in switches() and "contact_direction" not in switches()
    got = switches("--regrasp-length", "0.8", "--contact-direction", "off")
    assert got == {"regrasp_length": 0.8, "contact_direction": False}
    assert switches("--contact-direction", "on")["contact_direction"] is True
    with pytest.raises(SystemExit):
        switches("--contact-direction", "sideways")
    from mfjax.control.closed_loop import LoopConfig
    LoopConfig(**evaluate.ABLATIONS["Ours w/o closed loop"]).validate()  # no grasp rounds


def test_the_main_row_is_the_shipped_loop_and_stages_are_about_40_frames():
    from mfjax.control.cli import SHIPPED_REPLAN_TOLERANCE, shipped_loop_fields
    from mfjax.control.closed_loop import LoopConfig, replans_for
    # The shipped loop: LoopConfig's defaults but for the plan-following tolerance.
    main = LoopConfig(**evaluate.ABLATIONS[evaluate.MAIN]).validate()
    assert evaluate.main_fields(evaluate.ABLATIONS[evaluate.MAIN]) == {
        "replan_tolerance": SHIPPED_REPLAN_TOLERANCE}
    assert main == LoopConfig(replan_tolerance=SHIPPED_REPLAN_TOLERANCE)
    assert main.tolerance_on and LoopConfig().replan_tolerance == 0.0
    # The re-planning rows re-plan every segment, the former main loop among them.
    former = LoopConfig(**evaluate.ABLATIONS["Ours (re-plan every 15 frames)"]).validate()
    assert former == LoopConfig()
    for name in ("Ours-10frames (the paper's)", "Ours-5frames"):
        assert evaluate.ABLATIONS[name]["replan_tolerance"] == 0.0, name
    # Where the tolerance cannot apply, the shipped loop is LoopConfig's.
    assert shipped_loop_fields({"mode": "open_loop"}) == {}
    assert shipped_loop_fields({"mode": "full", "observe": "camera"}) == {}
    assert shipped_loop_fields({"finish_plan": True}) == {}
    assert shipped_loop_fields() == shipped_loop_fields({"mode": "full", "observe": "vertices"})
    # Rows 1-6 keep the numbers of earlier sessions' commands (--ablations 6: open loop).
    assert list(evaluate.ABLATIONS).index("Ours w/o closed loop") == 5
    for name, kw in evaluate.ABLATIONS.items():
        if kw["mode"] != "open_loop":
            assert kw["max_replans"] == replans_for(kw["replan_frames"]), name
    assert [replans_for(k) for k in (5, 10, 15, 20)] == [8, 4, 3, 2]
    with pytest.raises(ValueError, match="replan_frames"):
        replans_for(0)


def test_set_changes_the_main_loop_and_leaves_the_rows_their_own_fields(tmp_path):
    """--set FIELD=VALUE: the main loop takes it (replan_frames brings replans_for's plan
    cap), a Table III row keeps the fields it defines, and a bad or doubled --set is
    refused by name before any model loads."""
    from mfjax.control.closed_loop import LoopConfig
    args = evaluate.parse_args(["--out", "/tmp/unused", "--set", "replan_frames=20",
                                "--set", "regrasp_length=0.5"])
    sets = evaluate.loop_sets(args)
    kw, applied = evaluate.row_config(evaluate.MAIN, evaluate.ABLATIONS[evaluate.MAIN], args, sets)
    assert applied == {"replan_frames": 20, "max_replans": 2, "regrasp_length": 0.5}
    cfg = LoopConfig(**kw).validate()
    assert (cfg.replan_frames, cfg.max_replans, cfg.regrasp_length, cfg.mode) == (20, 2, 0.5, "full")
    five = "Ours-5frames"
    kw, applied = evaluate.row_config(five, evaluate.ABLATIONS[five], args, sets)
    assert applied == {"regrasp_length": 0.5}
    assert (kw["replan_frames"], kw["max_replans"]) == (5, 8)
    plain = evaluate.parse_args(["--out", "/tmp/unused"])
    assert evaluate.row_config(five, evaluate.ABLATIONS[five], plain, evaluate.loop_sets(plain)) == (
        evaluate.ABLATIONS[five], {})
    with pytest.raises(SystemExit, match="not_a_field"):
        evaluate.main(["--out", "/tmp/unused", "--set", "not_a_field=1"])
    with pytest.raises(SystemExit, match="regrasps repeats a flag"):
        evaluate.main(["--out", "/tmp/unused", "--regrasps", "1", "--set", "regrasps=2"])
    with pytest.raises(SystemExit, match="replan_frames"):
        evaluate.main(["--out", "/tmp/unused", "--set", "replan_frames=0"])
    # A row that sets its own tolerance (the re-planning rows) keeps it under --set.
    tol = evaluate.parse_args(["--out", "/tmp/unused", "--set", "replan_tolerance=0.05"])
    kw, applied = evaluate.row_config(five, evaluate.ABLATIONS[five], tol, evaluate.loop_sets(tol))
    assert kw["replan_tolerance"] == 0.0 and applied == {}
    kw, applied = evaluate.row_config(evaluate.MAIN, evaluate.ABLATIONS[evaluate.MAIN], tol,
                                      evaluate.loop_sets(tol))
    assert kw["replan_tolerance"] == 0.05 and applied == {"replan_tolerance": 0.05}
    # --set making the main loop one the tolerance cannot apply to drops the shipped one.
    for extra in (["mode=open_loop", "regrasps=0"], ["finish_plan=True"]):
        a = evaluate.parse_args(["--out", "/tmp/unused", *sum((["--set", e] for e in extra), [])])
        kw, _ = evaluate.row_config(evaluate.MAIN, evaluate.ABLATIONS[evaluate.MAIN], a,
                                    evaluate.loop_sets(a))
        assert "replan_tolerance" not in kw, extra
        LoopConfig(**kw).validate()
    a = evaluate.parse_args(["--out", "/tmp/unused", "--set", "mode=open_loop",
                             "--set", "replan_tolerance=1000"])  # asked for both: refused
    kw, _ = evaluate.row_config(evaluate.MAIN, evaluate.ABLATIONS[evaluate.MAIN], a,
                                evaluate.loop_sets(a))
    with pytest.raises(ValueError, match="replan_tolerance needs"):
        LoopConfig(**kw).validate()
    # A Table III row that cannot take a --set field is named; rows that do not run
    # (--zero-shot-only) are not checked, so such a run gets past the loop checks.
    with pytest.raises(SystemExit, match=r"row 'Ours-NextStep' \(with --set replan_tolerance=0.05\): "
                                         r"replan_tolerance needs mode=\"full\""):
        evaluate.main(["--out", "/tmp/unused", "--set", "replan_tolerance=0.05"])
    embeddings = os.path.join(os.path.dirname(__file__), "..", "data", "checkpoints",
                              "minilm_text_embeddings.npz")
    with pytest.raises(ValueError, match="no model checkpoint"):
        evaluate.main(["--out", str(tmp_path), "--zero-shot-only", "--set", "replan_tolerance=0.05",
                       "--cvae", str(tmp_path / "missing"), "--embeddings", embeddings])


def test_ablation_rows_select_table_three_in_parts():
    rows = lambda *flag: list(evaluate.ablation_rows(evaluate.parse_args(["--out", "/tmp/unused", *flag])))
    names = list(evaluate.ABLATIONS)
    assert rows() == names
    assert rows("--quick") == [evaluate.MAIN, "Ours w/o closed loop"]
    assert rows("--no-ablations") == [] and rows("--quick", "--no-ablations") == []
    assert rows("--ablations", "3,1,3") == [names[0], names[2]]  # table order, once each
    assert rows("--quick", "--ablations", "4") == [names[3]]     # explicit rows win
    assert rows("--ablations", "7") == [names[6]] == ["Ours (re-plan every 15 frames)"]
    for bad in ("0", "8", "x", ","):
        with pytest.raises(SystemExit, match="row numbers 1-7"):
            rows("--ablations", bad)
    with pytest.raises(SystemExit, match="exclude each other"):
        rows("--ablations", "1", "--no-ablations")
    with pytest.raises(SystemExit, match="row numbers 1-7"):  # parsed though no row runs
        evaluate.main(["--out", "/tmp/unused", "--arm-only", "--ablations", "8"])


def test_ablations_only_runs_table_three_alone_and_agrees_with_the_full_run(quick_run, tmp_path):
    _, full = quick_run
    out = str(tmp_path / "ablations")
    open_loop = list(evaluate.ABLATIONS).index("Ours w/o closed loop") + 1
    rc = evaluate.main(["--quick", "--out", out, "--categories", CAT, "--garments", "1",
                        "--resolution", "300", "--ablations-only", "--ablations", str(open_loop)])
    assert rc == 0
    text = open(os.path.join(out, "tables.md")).read()
    assert "Table III" in text and "Table I:" not in text and "Table II:" not in text
    assert not os.path.exists(os.path.join(out, "table1.csv"))
    (row,) = read_csv(os.path.join(out, "table3.csv"))
    ref = {r["method"]: r for r in read_csv(os.path.join(full, "table3.csv"))}[row["method"]]
    # The same garment, seed and loop: the part equals the full run's row.
    for key in ("rectangularity", "area_ratio", "success"):
        assert float(row[key]) == pytest.approx(float(ref[key]), abs=1e-6), key
    with pytest.raises(SystemExit, match="--ablations-only needs"):
        evaluate.main(["--out", out, "--ablations-only", "--no-ablations"])


def test_merged_episodes_rebuild_tables_one_and_three(quick_run, tmp_path):
    # Every Table I and III row of a run is the mean of its episode lines, the held-out
    # oracle's included, so merge_episodes rebuilds both tables from episodes.jsonl alone.
    from experiments import merge_episodes
    _, full = quick_run
    out = str(tmp_path / "merged")
    assert merge_episodes.main(["--out", out, full]) == 0
    for name, key in (("table1.csv", "set"), ("table3.csv", "method")):
        want = read_csv(os.path.join(full, name))
        got = read_csv(os.path.join(out, name))
        assert [(r["category"], r[key]) for r in got] == [(r["category"], r[key]) for r in want]
        for g, w in zip(got, want):
            for col in ("n", "rectangularity", "area_ratio", "success", "iou_with_oracle"):
                if w.get(col):
                    assert float(g[col]) == pytest.approx(float(w[col]), abs=1e-9), (name, col)


def test_zero_shot_only_is_the_full_runs_zero_shot_part(quick_run, tmp_path):
    _, full = quick_run
    out = str(tmp_path / "zero_shot")
    rc = evaluate.main(["--quick", "--out", out, "--categories", CAT, "--garments", "1",
                        "--resolution", "300", "--zero-shot-only"])
    assert rc == 0
    got = read_csv(os.path.join(out, "table1.csv"))
    want = {r["set"]: r for r in read_csv(os.path.join(full, "table1.csv"))}
    assert [r["set"] for r in got] == ["zero-shot oracle (heuristic)", "zero-shot (out-of-range shapes)"]
    for r in got:  # the same garments, seed and loop as the full run's rows
        for col in ("rectangularity", "area_ratio", "success"):
            assert float(r[col]) == pytest.approx(float(want[r["set"]][col]), abs=1e-6), col
    assert not os.path.exists(os.path.join(out, "table3.csv"))
    text = open(os.path.join(out, "tables.md")).read()
    assert "Table II" not in text and "Table V" not in text
    # Its other part: the held-out rows without the zero-shot ones.
    rest = str(tmp_path / "rest")
    assert evaluate.main(["--quick", "--out", rest, "--categories", CAT, "--garments", "1",
                          "--resolution", "300", "--no-zero-shot", "--no-ablations",
                          "--no-stages"]) == 0
    assert [r["set"] for r in read_csv(os.path.join(rest, "table1.csv"))] == [
        "oracle (heuristic)", "held-out garments"]
    for flags in (["--ablations-only"], ["--no-zero-shot"], ["--ablations", "1"], ["--stages-only"]):
        with pytest.raises(SystemExit, match="--zero-shot-only runs Table I's zero-shot rows alone"):
            evaluate.main(["--out", out, "--zero-shot-only", *flags])
