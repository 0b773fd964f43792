"""Paired comparison of closed-loop settings on the same garments, in one process.

  python -m experiments.compare_loops --category pants --garment-set zero-shot --seed 4321 \
      --garments 64 --batch 64 --out runs/cmp \
      --variant 'stack grasp_stack="bottom_up"' --variant 'plans4 max_replans=4'

Folds one draw of garments (evaluate's held-out or zero-shot set of a category) with the
shipped loop and with each `--variant` (a name, then LoopConfig FIELD=VALUE pairs over the
shipped loop's fields, values as Python literals), and counts, garment by garment, the
folds each variant gains and loses against the shipped loop, with an exact two-sided sign
test. Why one process: on a GPU, two runs of the same loop in two processes (or two
calls) differ garment by garment (session 42, H200: no final state of 64 alike, 6-10
successes of 64 flipped), while loops run in one process repeat their folds (63 of 64
final states alike between two loops whose difference never came into play). A
comparison across processes therefore carries that noise; this one does not.
`--deterministic` asks XLA for deterministic GPU kernels, after which two processes agree
too (session 43, H200: 32 of 32 final states alike, against 0 of 32 without; the loop ran
about 2.5x slower).

`--length-range LO,HI` keeps the drawn garments of a length in [LO, HI) metres. A garment's
key and observed points follow its row among those kept, so it folds otherwise than in the
whole draw's run; every loop of the run still folds it alike.

Writes DIR/episodes.jsonl (one row per garment and loop: metrics, subtype, length, per
stage the area ratio, plans, grasp rounds and the regrasp check's plan motion after the
stage's last round, `LoopTrace.check_motion`, null for a loop without regrasps) and
DIR/compare.md / compare.csv (one row per loop).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

SETS = ("held-out", "zero-shot")
REFERENCE = "shipped"


def parse_args(argv=None):
    from experiments.evaluate import CATS, STRETCH_KERNELS
    p = argparse.ArgumentParser(prog="python -m experiments.compare_loops", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--category", required=True, choices=CATS)
    p.add_argument("--garment-set", choices=SETS, default="held-out",
                   help="evaluate's held-out garments (fresh ones of the training distribution, "
                        "or --data's test split) or its zero-shot shapes")
    p.add_argument("--variant", action="append", default=[], metavar="'NAME FIELD=VALUE ...'",
                   help="a loop to compare with the shipped one (repeatable)")
    p.add_argument("--garments", type=int, default=64)
    p.add_argument("--seed", type=int, default=4321,
                   help="the garments' draw (evaluate's --seed; 4321 the validation draw)")
    p.add_argument("--data", help="dataset dir: its held-out garments (--garment-set held-out)")
    p.add_argument("--length-range", metavar="LO,HI", default=None,
                   help="metres: only the drawn garments whose length (y extent, waist or "
                        "collar to hem, as they lie) is in [LO, HI), e.g. 0,0.34 for the "
                        "shortest shorts of the zero-shot set")
    p.add_argument("--resolution", type=int, default=2000)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--pad-batches", choices=("auto", "on", "off"), default="auto")
    p.add_argument("--stretch-kernel", choices=STRETCH_KERNELS, default="xla")
    p.add_argument("--cvae")
    p.add_argument("--contact")
    p.add_argument("--embeddings", help=".npz of precomputed text embeddings")
    p.add_argument("--compile-cache", metavar="DIR")
    from experiments.gen_data import add_deterministic_flag
    add_deterministic_flag(p)
    return p.parse_args(argv)


def length_range(text: str | None) -> tuple[float, float] | None:
    """'LO,HI' -> (LO, HI) metres; None -> None. Raises ValueError naming the problem."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        lo, hi = (float(x) for x in parts)
    except ValueError:
        raise ValueError(f"--length-range {text!r}: expected LO,HI in metres") from None
    if not 0.0 <= lo < hi:
        raise ValueError(f"--length-range {text!r}: expected 0 <= LO < HI")
    return lo, hi


def garment_length(garment) -> float:
    """Metres: the y extent of the garment as it lies (waist or collar to hem)."""
    import numpy as np
    return float(np.ptp(np.asarray(garment.vertices)[:, 1]))


def parse_variant(spec: str) -> tuple[str, dict]:
    """'NAME FIELD=VALUE ...' -> (NAME, LoopConfig keyword arguments over the shipped
    loop's). Raises ValueError naming what is wrong."""
    from mfjax.control.cli import loop_overrides, shipped_loop_fields
    from mfjax.control.closed_loop import LoopConfig
    name, *pairs = spec.split()
    if not name or "=" in name:
        raise ValueError(f"--variant {spec!r}: expected a name first, then FIELD=VALUE pairs")
    if name == REFERENCE:
        raise ValueError(f"--variant {spec!r}: {REFERENCE!r} is the reference loop's name")
    if not pairs:
        raise ValueError(f"--variant {spec!r}: no FIELD=VALUE pair (it would be the shipped loop)")
    kw = loop_overrides(pairs)
    kw = {**shipped_loop_fields(kw), **kw}
    try:
        LoopConfig(**kw).validate()
    except (TypeError, ValueError) as e:
        raise ValueError(f"--variant {spec!r}: {e}") from None
    return name, kw


def sign_test_p(gained: int, lost: int) -> float:
    """Exact two-sided sign test of `gained` against `lost` changed outcomes (ties
    dropped): the probability, were either direction equally likely, of a split at least
    this uneven."""
    n, k = gained + lost, max(gained, lost)
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k, n + 1)) / 2.0 ** n)


def paired_summary(reference: dict, rows: dict) -> dict:
    """One loop against the reference, both {garment name: episode row}."""
    names = sorted(set(reference) & set(rows))
    if len(names) != len(reference):
        raise ValueError("paired_summary: the loops did not fold the same garments")
    gained = [g for g in names if rows[g]["success"] and not reference[g]["success"]]
    lost = [g for g in names if reference[g]["success"] and not rows[g]["success"]]
    alike = sum(rows[g]["rectangularity"] == reference[g]["rectangularity"]
                and rows[g]["area_ratio"] == reference[g]["area_ratio"] for g in names)
    mean = lambda key: sum(rows[g][key] for g in names) / len(names)
    return dict(garments=len(names), successes=sum(rows[g]["success"] for g in names),
                success=mean("success"), rectangularity=mean("rectangularity"),
                area_ratio=mean("area_ratio"), gained=len(gained), lost=len(lost),
                sign_p=sign_test_p(len(gained), len(lost)), alike=alike,
                gained_garments=gained, lost_garments=lost)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.garments < 1 or args.batch < 1:
        raise SystemExit("compare_loops: --garments and --batch must be >= 1")
    if not args.variant:
        raise SystemExit("compare_loops: give at least one --variant 'NAME FIELD=VALUE ...'")
    try:
        lengths = length_range(args.length_range)
        from mfjax.control.cli import shipped_loop_fields
        loops = {REFERENCE: shipped_loop_fields()}
        for spec in args.variant:
            name, kw = parse_variant(spec)
            if name in loops:
                raise ValueError(f"--variant {spec!r}: the name {name!r} is given twice")
            loops[name] = kw
    except ValueError as e:
        raise SystemExit(f"compare_loops: {e}")
    from experiments.gen_data import use_compile_cache, use_deterministic_ops
    use_deterministic_ops(args.deterministic)
    use_compile_cache(args.compile_cache)
    from experiments import evaluate as ev
    import numpy as np
    from tqdm import tqdm
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig
    from mfjax.language import stages_for

    garments = (ev.zero_shot_garments(args, args.category, args.garments)
                if args.garment_set == "zero-shot"
                else ev.held_out_garments(args, args.category, args.garments))
    if lengths is not None:
        garments = [g for g in garments if lengths[0] <= garment_length(g) < lengths[1]]
    if not garments:
        raise SystemExit(f"compare_loops: no {args.garment_set} garments of {args.category}"
                         + (f" with a length in {args.length_range}" if lengths else ""))
    try:
        planner = episode.load_planner(args.cvae, args.contact)
    except ValueError as e:
        raise SystemExit(f"compare_loops: {e}")
    encoder = None
    if args.embeddings:
        from mfjax.training.cvae import EmbeddingTable
        encoder = EmbeddingTable(args.embeddings)
    tasks = list(stages_for(args.category))
    stages = episode.stages_from_tasks(tasks, encoder)
    os.makedirs(args.out, exist_ok=True)
    episodes = open(os.path.join(args.out, "episodes.jsonl"), "w", buffering=1)
    by_loop = {}
    bar = tqdm(total=len(loops) * len(garments), desc="garments folded", unit="garment")
    for name, kw in loops.items():
        config = LoopConfig(**kw).validate()
        rows, t0 = {}, time.time()
        for s, chunk, n_real in ev.batches(garments, args):
            out = episode.run_closed_loop(planner, chunk, stages, seed=args.seed + s,
                                          config=config, sim_params=ev.sim_params(args),
                                          round_to=ev.round_to(args))
            checks = np.asarray(out["trace"].check_motion)  # [B, S], NaN: no check ran
            for b, g in enumerate(chunk[:n_real]):
                r = episode.score(args.category, g, out["final"][b])
                r.update(loop=name, fields=kw, garment=g.name, category=args.category,
                         garment_set=args.garment_set, seed=args.seed,
                         subtype=g.params.get("subtype") if isinstance(g.params, dict) else None,
                         length=garment_length(g), **ev.stage_diagnostics(g, out, b, config),
                         check_motion_per_stage=[None if math.isnan(m) else float(m)
                                                 for m in checks[b]])
                episodes.write(json.dumps(r) + "\n")
                rows[g.name] = r
            bar.update(n_real)
        by_loop[name] = rows
        print(f"{name}: {sum(r['success'] for r in rows.values())}/{len(rows)} folded in "
              f"{time.time() - t0:.0f} s", file=sys.stderr)
    bar.close()
    ref = by_loop[REFERENCE]
    table = []
    for name, rows in by_loop.items():
        s = paired_summary(ref, rows)
        table.append({"loop": name, "fields": json.dumps(loops[name]), **s})
    write_tables(args, table)
    return 0


def write_tables(args, table: list[dict]) -> None:
    from experiments.evaluate import markdown_table, write_csv
    cols = ["loop", "fields", "successes", "garments", "success", "gained", "lost", "sign_p",
            "alike", "rectangularity", "area_ratio"]
    head = (f"# {args.category}, {args.garment_set} garments, seed {args.seed}, resolution "
            f"{args.resolution}: each loop against {REFERENCE!r} on the same garments, one "
            f"process\n\n`alike`: garments whose final metrics equal the reference's; "
            f"`sign_p`: exact two-sided sign test of gained against lost\n\n")
    with open(os.path.join(args.out, "compare.md"), "w") as f:
        f.write(head + markdown_table(table, cols) + "\n")
        f.write("\n" if len(table) > 1 else "")
        for row in table[1:]:
            f.write(f"- {row['loop']}: gained {', '.join(row['gained_garments']) or '-'}; "
                    f"lost {', '.join(row['lost_garments']) or '-'}\n")
    write_csv(os.path.join(args.out, "compare.csv"), [{k: r[k] for k in cols} for r in table])


if __name__ == "__main__":
    raise SystemExit(main())
