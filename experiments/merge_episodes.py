"""Tables I and III from the episodes of one or more `experiments.evaluate` runs.

  python -m experiments.merge_episodes --out DIR RUN [RUN ...]

Each RUN is an evaluate output directory (its episodes.jsonl) or an episodes.jsonl file.
The tables can then be made in parts that run side by side (per category, `--no-zero-shot`
beside `--zero-shot-only`, `--ablations-only` rows) or by runs stopped by a time limit:
evaluate writes each episode as it finishes, so whatever a run folded counts. A garment
folded twice for the same row (a rerun) counts once, the first run's; runs that disagree
on it are named on stderr. Table II (phrasings that match the default plan reuse Table I's
episodes, not written again), Table IV and Table V are not rebuilt.

Writes DIR/tables.md, DIR/table1.csv and DIR/table3.csv, and prints the Markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.evaluate import (CATS, TABLE1_COLS, TABLE1_SETS, TABLE3_COLS,
                                  markdown_table, rate, summarize, write_csv)

EPISODE_KEYS = ("garment", "category", "table", "rectangularity", "area_ratio", "success")
# A rerun of a garment agrees with the first run when its scores are within this.
AGREE_TOL = 1e-6


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.merge_episodes", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="evaluate output directories or episodes.jsonl files")
    p.add_argument("--out", required=True)
    return p.parse_args(argv)


def episodes_path(run: str) -> str:
    path = os.path.join(run, "episodes.jsonl") if os.path.isdir(run) else run
    if not os.path.isfile(path):
        raise ValueError(f"{run}: no episodes.jsonl (not an evaluate output directory)")
    return path


def read_episodes(path: str) -> list[dict]:
    """The episode lines of one episodes.jsonl. A last line cut short (the run killed while
    writing it) is dropped; any other bad line is refused with its number."""
    with open(path) as f:
        lines = f.read().split("\n")
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            e = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: cut short
                print(f"merge_episodes: {path}: dropped the unfinished last line",
                      file=sys.stderr)
                continue
            raise ValueError(f"{path}:{i + 1}: not a JSON line") from None
        if e.get("table") == "V-stage":  # Table V's garment-stage lines: not merged
            continue
        missing = [k for k in EPISODE_KEYS if k not in e]
        if missing:
            raise ValueError(f"{path}:{i + 1}: episode without {', '.join(missing)}")
        if e["category"] not in CATS:
            raise ValueError(f"{path}:{i + 1}: unknown category {e['category']!r}")
        out.append(e)
    return out


def merge(runs: list[list[dict]]) -> tuple[list[dict], list[dict], list[str]]:
    """(Table I rows, Table III rows, disagreements) from the episodes of several runs.

    A row is one (category, tag); each garment counts once in it (the first run's
    episode). Rows come in evaluate's order: categories as `CATS`, Table I's sets as
    `TABLE1_SETS`, Table III's methods as they first appear.
    """
    groups: dict[tuple[str, str], dict[str, dict]] = {}
    disagree = []
    for episodes in runs:
        for e in episodes:
            rows = groups.setdefault((e["category"], e["table"]), {})
            first = rows.setdefault(e["garment"], e)
            if first is not e and (bool(first["success"]) != bool(e["success"]) or any(
                    abs(float(first[k]) - float(e[k])) > AGREE_TOL
                    for k in ("rectangularity", "area_ratio"))):
                disagree.append(f"{e['category']} {e['table']} {e['garment']}: "
                                f"{first['rectangularity']:.3f} / {first['area_ratio']:.3f} "
                                f"kept, {e['rectangularity']:.3f} / {e['area_ratio']:.3f} dropped")
    table1, table3 = [], []
    methods = list(dict.fromkeys(t[len("III-"):] for _, t in groups if t.startswith("III-")))
    for c in CATS:
        for tag, name in {**TABLE1_SETS, "I-meshes": "meshes (--meshes)"}.items():
            rows = list(groups.get((c, tag), {}).values())
            if rows:
                row = {"category": c, "set": name, **summarize(rows)}
                ious = [r["iou"] for r in rows if r.get("iou") is not None]
                if ious:  # the loop's rows beside an oracle (not the oracle's, nor meshes')
                    row["iou_with_oracle"] = rate(ious)
                table1.append(row)
        for m in methods:
            rows = list(groups.get((c, f"III-{m}"), {}).values())
            if rows:
                table3.append({"category": c, "method": m, **summarize(rows)})
    return table1, table3, disagree


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        paths = [episodes_path(r) for r in args.runs]
        runs = [read_episodes(p) for p in paths]
    except (ValueError, OSError) as e:
        raise SystemExit(f"merge_episodes: {e}")
    table1, table3, disagree = merge(runs)
    if not (table1 or table3):
        raise SystemExit(f"merge_episodes: no Table I or III episodes in {', '.join(paths)}")
    for d in disagree:
        print(f"merge_episodes: runs disagree on {d}", file=sys.stderr)
    os.makedirs(args.out, exist_ok=True)
    text = "# mfjax evaluation (merged)\n\nFrom: " + ", ".join(paths) + "."
    if disagree:
        text += f" {len(disagree)} garments folded differently by two runs (the first kept)."
    text += "\n\n"
    if table1:
        write_csv(os.path.join(args.out, "table1.csv"), table1)
        text += "## Table I: categories\n\n" + markdown_table(table1, TABLE1_COLS)
    if table3:
        write_csv(os.path.join(args.out, "table3.csv"), table3)
        text += "\n## Table III: ablations\n\n" + markdown_table(table3, TABLE3_COLS)
    with open(os.path.join(args.out, "tables.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
