"""`python -m experiments.compare_loops`: paired loop comparisons on one draw of garments.
The end-to-end run folds one no-sleeve garment at resolution 300 (as `evaluate --quick`'s
test does, so the shipped loop's compilation is shared through the persistent cache)."""

import csv
import json
import math
import os

import pytest

from experiments import compare_loops


def test_sign_test_is_the_exact_binomial_tail():
    assert compare_loops.sign_test_p(0, 0) == 1.0
    assert compare_loops.sign_test_p(5, 0) == pytest.approx(2 / 32)       # 2 * (1/2)^5
    # 12 against 5: 2 * sum_{i>=12} C(17, i) / 2^17 = 2 * 9402 / 131072
    assert compare_loops.sign_test_p(12, 5) == pytest.approx(2 * 9402 / 131072)
    assert compare_loops.sign_test_p(5, 12) == compare_loops.sign_test_p(12, 5)
    assert compare_loops.sign_test_p(3, 3) == 1.0                         # capped at 1
    brute = sum(math.comb(10, i) for i in range(10 + 1) if abs(2 * i - 10) >= 6) / 2 ** 10
    assert compare_loops.sign_test_p(8, 2) == pytest.approx(brute)


def test_paired_summary_counts_garment_by_garment():
    row = lambda ok, r=0.8, a=0.3: {"success": ok, "rectangularity": r, "area_ratio": a}
    ref = {"a": row(True), "b": row(False), "c": row(True), "d": row(False)}
    other = {"a": row(True), "b": row(True, 0.9), "c": row(False, 0.6), "d": row(True, 0.75)}
    s = compare_loops.paired_summary(ref, other)
    assert (s["successes"], s["gained"], s["lost"], s["alike"]) == (3, 2, 1, 1)
    assert s["gained_garments"] == ["b", "d"] and s["lost_garments"] == ["c"]
    assert s["sign_p"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same garments"):
        compare_loops.paired_summary(ref, {"a": row(True)})


def test_variants_are_shipped_fields_plus_their_own_and_bad_ones_are_named():
    name, kw = compare_loops.parse_variant("plans4 max_replans=4")
    assert name == "plans4" and kw == {"max_replans": 4, "replan_tolerance": 1000.0}
    _, kw = compare_loops.parse_variant("perstage replan_tolerance=(1000,0.05)")
    assert kw == {"replan_tolerance": (1000, 0.05)}
    # the open loop takes no tolerance (cli.shipped_loop_fields), but needs regrasps=0
    _, kw = compare_loops.parse_variant('ol mode="open_loop" regrasps=0')
    assert kw == {"mode": "open_loop", "regrasps": 0}
    for spec, msg in (("lonely", "no FIELD=VALUE"), ("x=1", "a name first"),
                      ("shipped max_replans=4", "reference"), ("a nofield=1", "LoopConfig's fields"),
                      ("a max_replans=0", "max_replans"), ('a mode="open_loop"', "regrasps=0")):
        with pytest.raises(ValueError, match=msg):
            compare_loops.parse_variant(spec)
    with pytest.raises(SystemExit, match="given twice"):
        compare_loops.main(["--out", "/tmp/unused", "--category", "pants",
                            "--variant", "a max_replans=4", "--variant", "a max_replans=2"])
    with pytest.raises(SystemExit, match="no model checkpoint"):
        compare_loops.main(["--out", "/tmp/unused", "--category", "pants", "--garments", "1",
                            "--resolution", "300", "--cvae", "/nonexistent/cvae",
                            "--variant", "a max_replans=4"])
    with pytest.raises(SystemExit, match="at least one --variant"):
        compare_loops.main(["--out", "/tmp/unused", "--category", "pants"])


def test_one_process_pairs_the_loops_and_repeats_an_identical_one(tmp_path):
    out = str(tmp_path / "cmp")
    rc = compare_loops.main(["--out", out, "--category", "no-sleeve", "--garments", "1",
                             "--batch", "1", "--resolution", "300", "--seed", "1234",
                             "--variant", "same regrasp_motion=0.8",
                             "--variant", "replan replan_tolerance=0.0"])
    assert rc == 0
    rows = [json.loads(l) for l in open(os.path.join(out, "episodes.jsonl"))]
    assert [r["loop"] for r in rows] == ["shipped", "same", "replan"]
    assert len({r["garment"] for r in rows}) == 1
    ship, same, _ = rows
    # the same loop twice in one process folds the garment the same
    assert (same["rectangularity"], same["area_ratio"]) == (ship["rectangularity"], ship["area_ratio"])
    for r in rows:
        assert len(r["check_motion_per_stage"]) == len(r["stage_area_ratio"]) == 1
        assert r["check_motion_per_stage"][0] >= 0.0 and r["length"] > 0.0
        assert r["subtype"] in ("tank-top", "vest", "sleeveless-dress")
    md = open(os.path.join(out, "compare.md")).read()
    assert "| same |" in md and "| replan |" in md
    with open(os.path.join(out, "compare.csv")) as f:
        table = {r["loop"]: r for r in csv.DictReader(f)}
    assert list(table) == ["shipped", "same", "replan"]
    assert table["same"]["alike"] == "1" and table["same"]["gained"] == table["same"]["lost"] == "0"
    assert float(table["shipped"]["sign_p"]) == 1.0


def test_length_range_keeps_garments_by_their_y_extent():
    assert compare_loops.length_range(None) is None
    assert compare_loops.length_range("0,0.34") == (0.0, 0.34)
    for bad in ("0.3", "a,b", "0.4,0.3", "-1,2"):
        with pytest.raises(ValueError, match="--length-range"):
            compare_loops.length_range(bad)
    import numpy as np
    from mfjax.garments import sample_garments
    g = sample_garments(1234, "pants", 1, resolution=300)[0]
    v = np.asarray(g.vertices)
    assert compare_loops.garment_length(g) == pytest.approx(v[:, 1].max() - v[:, 1].min())
    with pytest.raises(SystemExit, match=r"with a length in 5,6"):
        compare_loops.main(["--out", "/tmp/unused", "--category", "pants", "--garments", "1",
                            "--resolution", "300", "--length-range", "5,6",
                            "--variant", "a max_replans=2"])
