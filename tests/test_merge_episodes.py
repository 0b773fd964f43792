"""`python -m experiments.merge_episodes`: Tables I and III rebuilt from episode lines,
checked against counts made by hand on small synthetic runs (duplicates across runs, a
disagreeing rerun, Table V lines, a cut-short last line, bad input)."""

from __future__ import annotations

import csv
import json
import os

import pytest

from experiments import merge_episodes


def episode(garment, table, success, rect, area, category="pants", iou=None):
    e = {"garment": garment, "category": category, "table": table, "success": success,
         "rectangularity": rect, "area_ratio": area}
    if iou is not None:
        e["iou"] = iou
    return e


def write_run(path, episodes, tail=""):
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "episodes.jsonl"), "w") as f:
        f.write("".join(json.dumps(e) + "\n" for e in episodes) + tail)
    return str(path)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_rows_count_each_garment_once_in_evaluates_order(tmp_path, capsys):
    a = write_run(tmp_path / "a", [
        episode("s0", "I-held-out", True, 0.8, 0.30, iou=0.6),
        episode("s1", "I-held-out", False, 0.6, 0.45, iou=0.4),
        episode("z0", "I-zero-shot", True, 0.9, 0.20, iou=0.7),
        episode("s0", "III-Ours-5frames", False, 0.5, 0.50),
        {"garment": "s0", "category": "pants", "table": "V-stage", "task_id": 3},
    ], tail='{"garment": "s2", "categ')  # killed while writing its last line
    b = write_run(tmp_path / "b", [
        episode("s1", "I-held-out", False, 0.6, 0.45, iou=0.4),   # the same rerun: once
        episode("s2", "I-held-out", True, 0.9, 0.35, iou=0.8),
        episode("s0", "I-oracle", True, 0.85, 0.30),
        episode("t0", "I-held-out", True, 0.75, 0.40, category="no-sleeve", iou=0.5),
        episode("m0", "I-meshes", True, 0.8, 0.35),                # no oracle: no IoU
        episode("s0", "III-Ours-5frames", True, 0.8, 0.30),       # disagrees: first kept
    ])
    out = str(tmp_path / "merged")
    assert merge_episodes.main(["--out", out, a, b]) == 0
    t1 = read_csv(os.path.join(out, "table1.csv"))
    # evaluate's order: categories as CATS, then oracle, held-out, zero-shot oracle, zero-shot.
    assert [(r["category"], r["set"]) for r in t1] == [
        ("no-sleeve", "held-out garments"), ("pants", "oracle (heuristic)"),
        ("pants", "held-out garments"), ("pants", "zero-shot (out-of-range shapes)"),
        ("pants", "meshes (--meshes)")]
    held = t1[2]
    assert int(held["n"]) == 3  # s0, s1, s2: s1's rerun counted once
    assert float(held["success"]) == pytest.approx(2 / 3)
    assert float(held["rectangularity"]) == pytest.approx((0.8 + 0.6 + 0.9) / 3)
    assert float(held["area_ratio"]) == pytest.approx((0.30 + 0.45 + 0.35) / 3)
    assert float(held["iou_with_oracle"]) == pytest.approx((0.6 + 0.4 + 0.8) / 3)
    assert t1[1]["iou_with_oracle"] == ""  # the oracle's own row has none
    assert t1[4]["iou_with_oracle"] == ""  # nor the meshes' (folded without an oracle)
    (t3,) = read_csv(os.path.join(out, "table3.csv"))
    assert (t3["method"], int(t3["n"]), float(t3["success"])) == ("Ours-5frames", 1, 0.0)
    err = capsys.readouterr().err
    assert "unfinished last line" in err
    assert "disagree on pants III-Ours-5frames s0" in err
    text = open(os.path.join(out, "tables.md")).read()
    assert "0.67 (rect ≥ 0.7, area ≤ 0.4)" in text and "1 garments folded differently" in text


def test_bad_runs_are_refused_by_name(tmp_path):
    with pytest.raises(SystemExit, match="no episodes.jsonl"):
        merge_episodes.main(["--out", str(tmp_path / "o"), str(tmp_path / "missing")])
    bad = write_run(tmp_path / "bad", [episode("s0", "I-held-out", True, 0.8, 0.3)],
                    tail="not json\n" + json.dumps(episode("s1", "I-held-out", True, 0.8, 0.3)) + "\n")
    with pytest.raises(SystemExit, match=r"bad/episodes.jsonl:2: not a JSON line"):
        merge_episodes.main(["--out", str(tmp_path / "o"), bad])
    short = write_run(tmp_path / "short", [{"garment": "s0", "category": "pants", "table": "I-held-out"}])
    with pytest.raises(SystemExit, match="episode without rectangularity, area_ratio, success"):
        merge_episodes.main(["--out", str(tmp_path / "o"), short])
    socks = write_run(tmp_path / "socks", [episode("s0", "I-held-out", True, 0.8, 0.3, category="socks")])
    with pytest.raises(SystemExit, match="unknown category 'socks'"):
        merge_episodes.main(["--out", str(tmp_path / "o"), socks])
    stages = write_run(tmp_path / "stages", [{"garment": "s0", "category": "pants", "table": "V-stage"}])
    with pytest.raises(SystemExit, match="no Table I or III episodes"):
        merge_episodes.main(["--out", str(tmp_path / "o"), stages])
