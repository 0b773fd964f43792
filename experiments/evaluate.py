"""The paper's tables in our simulator: Table I (categories, held-out and zero-shot
garments), Table II (seen vs unseen instruction phrasings), Table III (ablations).

  python -m experiments.evaluate --out DIR [--quick] [--data DATASET] [--garments N]
      [--meshes DIR_OF_OBJS] [--cvae STEM] [--contact STEM]

Table IV (not in --quick unless --arm): the held-out garments of Table I folded by two
xArm6 arms (`robot="arm"`) beside the floating grippers: both success rates, their
agreement per garment (issue 10: >= 80 %), unreachable waypoints and skipped grasps.
`--arm-only` runs Table I's held-out rows and Table IV only.

Table V (issue 6: the trajectory model's error after execution): every stage of the
held-out garments executed by the closed loop from the oracle's state before that stage
and compared with the oracle's frames of the stage (the ground truth a dataset record
holds), beside the error of the loop's first plan from the same start and the still
baseline (`mfjax.control.episode.execute_stages`). On in full runs for every held-out
garment (`--stage-garments N` for fewer, `--no-stages` to skip); in --quick for one
garment per category. `--stages-only` runs the oracle and Table V only.

`--ablations 1,3` runs only those rows of Table III and `--categories` only some
categories, so the tables can be made in parts (each a few compilations of the loop);
`--compile-cache DIR` keeps the compilations for a rerun or another part; `--ablations-only`
runs Table III's rows alone, beside a `--no-ablations` run of the other tables, and
`--zero-shot-only` Table I's zero-shot rows alone, beside a `--no-zero-shot` run.
`python -m experiments.merge_episodes` makes Tables I and III from the episodes.jsonl of
such parts (or of runs stopped by a time limit). Every fold uses the XLA stretch passes
by default (`--stretch-kernel xla`): on a GPU, where an evaluation is bound by compilation,
the fused Pallas kernel (`auto` or `pallas`) made the oracle's stage rollout
(`jit_rollout_stage`) take 3-4 min to compile for pants [H100, H200], while with the XLA
passes a 64-garment pants part with both the oracle and the loop ran in 345 s beside two
other processes, and the loop alone in 191 s, compilation included [H200, session 37].

Writes DIR/tables.md, DIR/table1.csv, DIR/table2.csv, DIR/table3.csv, DIR/table4.csv,
DIR/table5.csv, DIR/episodes.jsonl (one line per folded garment, with the area ratio
after each of its stages and the plans each ran, and one per garment-stage of Table V)
and DIR/final_states.png (contact sheet). Success thresholds
(mfjax.metrics.SUCCESS_THRESHOLDS) are printed beside every success rate.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

import numpy as np

from mfjax.control.cli import add_grasp_round_flags, grasp_round_switches, shipped_loop_fields
from mfjax.sim_options import STRETCH_KERNELS

CATS = ("no-sleeve", "short-sleeve", "long-sleeve", "pants")
# Table III rows: name -> LoopConfig overrides. MAIN (the shipped loop: segments of 15
# frames, each grasp round following its plan to the plan's end before planning again,
# `cli.shipped_loop_fields`) is every other table's loop; the paper's own loop re-plans
# every 10 frames ("Ours-10frames"), and the last row is the main loop of sessions 8-40,
# which re-plans every 15. The re-planning rows set their tolerance 0 themselves, so
# `--set replan_tolerance` leaves them as named. The ablations of the loop keep MAIN's
# segment length. max_replans is `closed_loop.replans_for(replan_frames)` (stages of
# about 40 frames; a test checks it). Rows keep their numbers (--ablations R) from
# before the last was added.
MAIN = "Ours (follow each plan to its end)"
ABLATIONS = {
    MAIN: dict(mode="full", replan_frames=15, max_replans=3, **shipped_loop_fields()),
    "Ours-10frames (the paper's)": dict(mode="full", replan_frames=10, max_replans=4,
                                        replan_tolerance=0.0),
    "Ours-5frames": dict(mode="full", replan_frames=5, max_replans=8, replan_tolerance=0.0),
    "Ours-NextStep": dict(mode="next_step", replan_frames=15, max_replans=3),
    "Ours w/o contact model": dict(mode="no_contact", replan_frames=15, max_replans=3),
    # One plan per stage, executed in segments until it ends (20 frames: two of 15), and
    # one grasp round (a later round would observe and plan again).
    "Ours w/o closed loop": dict(mode="open_loop", replan_frames=15, max_replans=2, regrasps=0),
    "Ours (re-plan every 15 frames)": dict(mode="full", replan_frames=15, max_replans=3,
                                           replan_tolerance=0.0),
}

# Table I's rows: the episodes.jsonl tag of each set -> its name in the table (one order).
TABLE1_SETS = {
    "I-oracle": "oracle (heuristic)",
    "I-held-out": "held-out garments",
    "I-zero-shot-oracle": "zero-shot oracle (heuristic)",
    "I-zero-shot": "zero-shot (out-of-range shapes)",
}
TABLE1_COLS = ["category", "set", "n", "rectangularity", "area_ratio", "success", "iou_with_oracle"]
TABLE3_COLS = ["category", "method", "n", "rectangularity", "area_ratio", "success"]

# --grasp-stack's choices -> LoopConfig.grasp_stack
GRASP_STACK = {"off": False, "all": True, "bottom_up": "bottom_up"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="a small CPU version (CI)")
    p.add_argument("--data", help="dataset dir: its held-out garments are evaluated")
    p.add_argument("--garments", type=int, default=None, help="garments per category")
    p.add_argument("--categories", default=",".join(CATS))
    p.add_argument("--meshes", help="folder of OBJ/PLY/GLB garments for the zero-shot table")
    p.add_argument("--cvae")
    p.add_argument("--contact")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--pad-batches", choices=("auto", "on", "off"), default="auto",
                   help="pad the last batch of a set to --batch (repeating its last garment, "
                   "scored once) and round capacities up, so every batch reuses one compiled "
                   "loop; auto: on for accelerators, off on the CPU (where padding costs "
                   "compute)")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--resolution", type=int, default=2000)
    p.add_argument("--no-ablations", action="store_true")
    p.add_argument("--ablations", default=None, metavar="ROWS",
                   help="Table III rows to run, by number in the table's order (1 ours, "
                        "2 the paper's 10 frames, 3 5 frames, 4 next step, 5 w/o contact "
                        "model, 6 w/o closed loop, 7 re-plan every 15 frames: the main "
                        "loop of sessions 8-40), comma-separated, e.g. 1,3; default all "
                        "(--quick: 1 and 6); so the table can be run in parts")
    p.add_argument("--ablations-only", action="store_true",
                   help="only Table III's rows (--ablations) on the held-out garments: no "
                        "oracle, no Tables I, II, IV, V (another part of the tables, e.g. "
                        "in parallel with a --no-ablations run)")
    p.add_argument("--grasp-stack", nargs="?", const="all", default=None,
                   choices=tuple(GRASP_STACK),
                   help="where grippers pinch the whole cloth stack at each contact "
                        "(LoopConfig.grasp_stack): off, all stages (the flag alone) or "
                        "bottom_up (the bottom-up stages alone); default: LoopConfig's")
    p.add_argument("--contact-primary-motion", type=float, default=None,
                   help="at least one contact among the points the plan moves at least this "
                        "fraction of the most (LoopConfig.contact_primary_motion; 0: off; "
                        "default: LoopConfig's)")
    p.add_argument("--replan-tolerance", type=float, default=None,
                   help="metres: re-plan only when the observed cloud has left the executed "
                        "plan by more than this mean distance (LoopConfig.replan_tolerance; "
                        "0: re-plan every segment; default: each row's own, the main loop's "
                        "1000 (follow each plan to its end) and the re-planning rows' 0); "
                        "sets it in every full-mode row")
    add_grasp_round_flags(p, "; every row but the open loop's")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a LoopConfig field of the main loop (Tables I, II, IV, V and Table "
                        "III's first row), e.g. --set replan_frames=20 (repeatable; "
                        "max_replans then follows closed_loop.replans_for unless set too); "
                        "Table III's other rows take it unless the row defines that field")
    p.add_argument("--arm", action="store_true", help="Table IV (arms vs floating) also in --quick")
    p.add_argument("--no-arm", action="store_true", help="skip Table IV")
    p.add_argument("--arm-only", action="store_true",
                   help="only Table I's held-out rows and Table IV (arm vs floating agreement)")
    p.add_argument("--no-stages", action="store_true", help="skip Table V")
    p.add_argument("--stages-only", action="store_true",
                   help="only the oracle and Table V (per-stage execution vs ground truth)")
    p.add_argument("--no-zero-shot", action="store_true",
                   help="skip Table I's zero-shot rows (beside a --zero-shot-only run)")
    p.add_argument("--zero-shot-only", action="store_true",
                   help="only Table I's zero-shot rows (the oracle's and the loop's folds of "
                        "the out-of-range shapes): the other part of a Table I run split "
                        "over two processes, beside a --no-zero-shot run")
    p.add_argument("--stage-garments", type=int, default=None,
                   help="garments per category in Table V (default: all held-out; 1 in --quick)")
    p.add_argument("--compile-cache", metavar="DIR",
                   help="persistent XLA compilation cache directory: a rerun (or another "
                        "table's run) of the same loops skips their compilation")
    from experiments.gen_data import add_deterministic_flag
    add_deterministic_flag(p)
    p.add_argument("--stretch-kernel", choices=STRETCH_KERNELS, default="xla",
                   help="SimParams.stretch_kernel of every fold (loop and oracle): XLA passes "
                        "(xla, the default: they compile faster on a GPU, where compilation "
                        "is most of an evaluation), the fused Pallas kernel on GPUs only "
                        "(auto) or always (pallas)")
    p.add_argument("--embeddings", help=".npz of precomputed text embeddings (machines without "
                   "the MiniLM weights); Table II then needs the real encoder and is skipped "
                   "when it is missing")
    return p.parse_args(argv)


def loop_switches(args, mode: str = "full") -> dict:
    """LoopConfig fields set from the command line (the rest stay LoopConfig's defaults)
    for a loop of `mode` (the tolerance switch compares with a whole plan: "full" only;
    grasp rounds re-plan, so not in the open loop)."""
    out = {}
    if args.grasp_stack is not None:
        out["grasp_stack"] = GRASP_STACK[args.grasp_stack]
    if args.contact_primary_motion is not None:
        out["contact_primary_motion"] = args.contact_primary_motion
    if args.replan_tolerance is not None and mode == "full":
        out["replan_tolerance"] = args.replan_tolerance
    out.update(grasp_round_switches(args))
    if mode == "open_loop":  # its row sets regrasps=0: a later round would plan again
        out.pop("regrasps", None)
    return out


def loop_sets(args) -> dict:
    """The --set fields, parsed once: `--set replan_frames=F` brings `replans_for(F)` plans
    unless max_replans is set too. Raises ValueError for a bad --set or one that repeats
    a switch flag."""
    from mfjax.control.cli import loop_overrides
    from mfjax.control.closed_loop import replans_for
    sets = loop_overrides(args.set)
    twice = sorted(set(sets) & set(loop_switches(args)))
    if twice:
        raise ValueError(f"--set {', '.join(twice)} repeats a flag that sets the same field")
    if "replan_frames" in sets and "max_replans" not in sets:
        sets["max_replans"] = replans_for(int(sets["replan_frames"]))
    return sets


def row_config(name: str, row_kw: dict, args, sets: dict) -> tuple[dict, dict]:
    """(LoopConfig fields, the `sets` fields applied) of Table III's row `name` (MAIN:
    every other table's loop): the row's own fields, the switch flags', then `sets`'
    (`loop_sets`). A field that a row other than MAIN defines itself (its mode, segment
    length, plan cap) stays the row's."""
    applied = {k: v for k, v in sets.items() if name == MAIN or k not in row_kw}
    kw = {**row_kw, **loop_switches(args, row_kw["mode"]), **applied}
    if name == MAIN and "replan_tolerance" not in applied and args.replan_tolerance is None:
        # The shipped tolerance goes with the loop it applies to: --set mode=open_loop or
        # finish_plan=True make the main loop one that re-plans by its own rule.
        kw.pop("replan_tolerance", None)
        kw.update(shipped_loop_fields(kw))
    return kw, applied


def main_fields(kw: dict) -> dict:
    """The fields of a loop's `kw` (a `row_config`) that differ from `LoopConfig`'s
    defaults: what the tables' header says of the main loop."""
    from mfjax.control.closed_loop import LoopConfig
    default = LoopConfig()
    return {k: v for k, v in kw.items() if getattr(default, k) != v}


def ablation_rows(args) -> dict:
    """Table III's rows to run (name -> LoopConfig overrides) from --ablations /
    --no-ablations / --quick; a bad --ablations is refused with the valid numbers."""
    names = list(ABLATIONS)
    if args.ablations is not None:
        if args.no_ablations:
            raise SystemExit("evaluate: --ablations and --no-ablations exclude each other")
        try:
            rows = [int(r) for r in args.ablations.split(",") if r.strip()]
        except ValueError:
            rows = []
        if not rows or any(not 1 <= r <= len(names) for r in rows):
            raise SystemExit(f"evaluate: --ablations {args.ablations!r}: expected row numbers "
                             f"1-{len(names)}, comma-separated ({', '.join(f'{i + 1} {n}' for i, n in enumerate(names))})")
        return {names[r - 1]: ABLATIONS[names[r - 1]] for r in sorted(set(rows))}
    if args.no_ablations:
        return {}
    if args.quick:
        return {k: ABLATIONS[k] for k in (MAIN, "Ours w/o closed loop")}
    return dict(ABLATIONS)


def held_out_garments(args, category: str, n: int):
    """Test-split garments of the dataset (rebuilt from its config), else fresh ones."""
    from mfjax.garments import procedural, sample_garments
    if args.data:
        from mfjax.folding import generate as gen
        with open(os.path.join(args.data, "config.json")) as f:
            cfg = json.load(f)["config"]
        config = gen.GenConfig(**{k: v for k, v in cfg.items() if k in gen.GenConfig.__dataclass_fields__})
        params = gen.garment_params(config, category)
        base = gen.CATEGORY_ID_BASE * CATS.index(category)
        test = [i for i in range(len(params)) if (base + i) % config.test_every == 0][:n]
        return [procedural.build_garment(category, params[i], resolution=config.resolution,
                                         name=f"{category}-{i:05d}") for i in test]
    return sample_garments(args.seed, category, n, resolution=args.resolution)


def zero_shot_garments(args, category: str, n: int):
    """Garments from parameter ranges outside the training distribution.

    Every length and width of the sampled parameter vector is scaled by 1.2 or 0.8 (the
    training distribution's ranges are the sampler's); vectors whose outline becomes
    invalid are skipped.
    """
    from mfjax.garments import procedural
    rng = np.random.default_rng(args.seed + 7)
    out = []
    vecs = procedural.sample_params(args.seed + 99, category, 4 * n)
    for j, v in enumerate(vecs):
        if len(out) == n:
            break
        v = np.array(v, np.float64)
        scale = 1.2 if rng.random() < 0.5 else 0.8
        v[1:] = v[1:] * np.where(np.abs(v[1:]) > 0.05, scale, 1.0)  # metres-sized entries
        try:
            out.append(procedural.build_garment(category, v, resolution=args.resolution,
                                                name=f"zeroshot-{category}-{j:04d}"))
        except ValueError:
            continue
    return out


def rate(xs):
    return float(np.mean(xs)) if len(xs) else float("nan")


def summarize(rows):
    return {"n": len(rows), "rectangularity": rate([r["rectangularity"] for r in rows]),
            "area_ratio": rate([r["area_ratio"] for r in rows]),
            "success": rate([r["success"] for r in rows])}


def markdown_table(rows, cols) -> str:
    """A Markdown table of `rows` (dicts) in columns `cols`; a row's success rate is
    printed with its category's thresholds (`metrics.SUCCESS_THRESHOLDS`)."""
    from mfjax import metrics
    head = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
    body = ""
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            if c == "success" and "category" in r:
                t = metrics.SUCCESS_THRESHOLDS[r["category"]]
                v = f"{v:.2f} (rect ≥ {t['min_rectangularity']}, area ≤ {t['max_area_ratio']})"
            elif isinstance(v, float):
                v = f"{v:.3f}"
            cells.append(str(v))
        body += "| " + " | ".join(cells) + " |\n"
    return head + body


def write_csv(path: str, rows: list[dict]) -> None:
    """`rows` (dicts) as a CSV with every key a column (sorted); nothing for no rows."""
    if not rows:
        return
    keys = sorted({k for r in rows for k in r})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def padded(args) -> bool:
    if args.pad_batches == "auto":
        import jax
        return jax.default_backend() != "cpu"
    return args.pad_batches == "on"


def round_to(args) -> int | None:
    """Capacity rounding (`sim.build_batch`) when batches are padded: batches of garments of
    similar size then share one compiled program."""
    return 256 if padded(args) else None


def sim_params(args):
    """The simulator's parameters of every fold in the run (`--stretch-kernel`)."""
    from mfjax import sim
    return sim.SimParams(stretch_kernel=args.stretch_kernel)


def batches(garments, args):
    """(start, chunk, number of real garments) in batches of args.batch; with padding the
    last chunk is filled up with its last garment (same shapes, one compiled program; the
    garment keys depend on the row, so the real rows fold as without padding)."""
    for s in range(0, len(garments), args.batch):
        chunk = list(garments[s:s + args.batch])
        n = len(chunk)
        if padded(args) and n < args.batch:
            chunk += [chunk[-1]] * (args.batch - n)
        yield s, chunk, n


def stage_diagnostics(garment, out: dict, b: int, config) -> dict:
    """Where garment b of a `run_closed_loop` batch `out` (folded with `config`) falls
    short: the area ratio after each stage (its settle included), the plans each stage ran
    (max_replans a round: the cap) and its grasp rounds."""
    from mfjax import metrics
    per = config.frames_per_stage
    stage_ends = out["frames"][b, per - 1::per, :garment.num_vertices]
    return dict(stage_area_ratio=[float(metrics.area_ratio(garment.vertices, x))
                                  for x in stage_ends],
                plans_per_stage=out["trace"].plans_used[b].tolist(),
                grasp_rounds_per_stage=out["trace"].rounds_used[b].tolist())


def pad_rows(a, rows: int):
    """a [n, ...] with its last row repeated up to `rows`."""
    a = np.asarray(a)
    return a if a.shape[0] >= rows else np.concatenate([a, np.repeat(a[-1:], rows - a.shape[0], 0)])


def stage_table(planner, garments, category, task_ids, oracle, encoder, loop_kw, args,
                episodes):
    """Table V rows of one category (one per stage), and its garment-stage lines in
    `episodes`: `episode.execute_stages` in batches of args.batch with the main loop's
    fields `loop_kw` (a `row_config`), the oracle's frames (`episode.run_oracle` of a
    superset of the garments, first rows) as ground truth."""
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig

    stages = episode.stages_from_tasks(task_ids, encoder)
    config = LoopConfig(**loop_kw).validate()
    per_stage = {t: [] for t in task_ids}
    t0 = time.time()
    for s, chunk, n in batches(garments, args):
        part = {**oracle, "stage_frames": [pad_rows(f[s:s + n], len(chunk))
                                           for f in oracle["stage_frames"]]}
        for res in episode.execute_stages(planner, chunk, stages, seed=args.seed + s,
                                          config=config, oracle=part, round_to=round_to(args),
                                          sim_params=sim_params(args)):
            for b, g in enumerate(chunk[:n]):
                r = {k: float(v[b]) for k, v in res.metrics.items()}
                r.update(garment=g.name, category=category, table="V-stage", task_id=res.task_id,
                         plans_used=int(res.plans_used[b]), error_bits=int(res.error_bits[b]))
                episodes.write(json.dumps(r) + "\n")
                per_stage[res.task_id].append(r)
    seconds = time.time() - t0
    print(f"Table V {category}: {len(garments)} garments x {len(task_ids)} stages in "
          f"{seconds:.0f} s (compilation included)", file=sys.stderr)
    rows = []
    for tid, rs in per_stage.items():
        row = {"category": category, "stage": tid, "n": len(rs), "seconds": round(seconds, 1),
               "plans_used": rate([r["plans_used"] for r in rs]),
               "nonfinite": int(sum(not np.isfinite(r["exec_l2_final"]) for r in rs))}
        for k in episode.STAGE_METRICS:
            v = np.array([r[k] for r in rs], np.float64)
            row[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        rows.append(row)
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    cats = [c for c in args.categories.split(",") if c]
    bad = [c for c in cats if c not in CATS]
    if bad or not cats:
        raise SystemExit(f"evaluate: unknown --categories {bad or args.categories!r}; "
                         f"choose from {', '.join(CATS)}")
    if args.garments is not None and args.garments < 1:
        raise SystemExit(f"evaluate: --garments must be >= 1, got {args.garments}")
    if args.ablations_only and (args.arm_only or args.stages_only or args.no_ablations):
        raise SystemExit("evaluate: --ablations-only needs Table III rows and excludes "
                         "--arm-only, --stages-only and --no-ablations")
    if args.zero_shot_only and (args.ablations_only or args.arm_only or args.stages_only
                                or args.no_zero_shot or args.ablations is not None):
        raise SystemExit("evaluate: --zero-shot-only runs Table I's zero-shot rows alone and "
                         "excludes --ablations-only, --arm-only, --stages-only, --ablations "
                         "and --no-zero-shot")
    from experiments.gen_data import use_compile_cache, use_deterministic_ops
    use_deterministic_ops(args.deterministic)
    use_compile_cache(args.compile_cache)
    from mfjax import render
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig
    from mfjax.sim import stretch_kernel
    from mfjax.language import (InstructionError, join_steps, match_instruction,
                                sample_instruction, stages_for)
    from tqdm import tqdm

    # Every loop's fields, checked against LoopConfig's bounds before any model loads.
    # Rows keep their names; one that --set changed says so in Table III.
    # Only the rows that run are checked: --zero-shot-only and --arm-only run no Table III.
    try:
        sets = loop_sets(args)
        main_kw, main_set = row_config(MAIN, ABLATIONS[MAIN], args, sets)
        LoopConfig(**main_kw).validate()
    except (TypeError, ValueError) as e:
        raise SystemExit(f"evaluate: {e}")
    rows = ablation_rows(args)  # (parses --ablations in every mode)
    ablations = {}
    for name, kw in ({} if args.zero_shot_only or args.arm_only else rows).items():
        kw, applied = row_config(name, kw, args, sets)
        what = ", ".join(f"{k}={v}" for k, v in applied.items())
        try:
            LoopConfig(**kw).validate()
        except (TypeError, ValueError) as e:
            given = f" (with --set {what})" if applied else ""
            raise SystemExit(f"evaluate: Table III's row {name!r}{given}: {e}")
        ablations[f"{name} [set {what}]" if applied else name] = kw

    encoder = None
    if args.embeddings:
        from mfjax.training.cvae import EmbeddingTable
        encoder = EmbeddingTable(args.embeddings)
    try:  # Table II matches free text: it needs the real sentence encoder.
        from mfjax.language import default_encoder
        text_encoder = default_encoder()
    except (ValueError, ImportError, OSError) as e:
        text_encoder = None
        print(f"Table II skipped: {e}", file=sys.stderr)

    n = args.garments or (2 if args.quick else 50)
    os.makedirs(args.out, exist_ok=True)
    planner = episode.load_planner(args.cvae, args.contact)
    # Line-buffered: a run stopped by a time limit keeps every episode it finished.
    episodes = open(os.path.join(args.out, "episodes.jsonl"), "w", buffering=1)
    finals, titles = [], []
    t0 = time.time()

    def run(garments, category, task_ids, cfg_kw, tag, oracle_finals=None, instruction=None):
        stages = episode.stages_from_tasks(task_ids, encoder or text_encoder)
        config = LoopConfig(**cfg_kw).validate()  # cfg_kw: a row_config
        rows = []
        t_run = time.time()
        for s, chunk, n_real in batches(garments, args):
            out = episode.run_closed_loop(planner, chunk, stages, seed=args.seed + s, config=config,
                                          sim_params=sim_params(args), round_to=round_to(args))
            for b, g in enumerate(chunk[:n_real]):
                ref = None if oracle_finals is None else oracle_finals[g.name]
                r = episode.score(category, g, out["final"][b], ref)
                r.update(garment=g.name, category=category, table=tag, instruction=instruction,
                         task_ids=stages.task_ids, seconds=round(time.time() - t_run, 2),
                         **stage_diagnostics(g, out, b, config))
                arm = out["trace"].arm
                if arm is not None:
                    r.update(arm_unreachable=int(arm.unreachable[b].sum()),
                             arm_colliding=int(arm.colliding[b].sum()),
                             arm_grasps_skipped=int(arm.grasp_skipped[b].sum()),
                             arm_max_error=float(arm.max_error[b].max()))
                episodes.write(json.dumps(r) + "\n")
                rows.append(r)
                if tag == "I-held-out" and b == 0:
                    finals.append(out["final"][b][: g.num_vertices])
                    titles.append(f"{category} {'ok' if r['success'] else 'fail'}")
        return rows

    def run_oracle(garments, category, tag=None):
        """The heuristic fold of `garments`: (its run, finals by garment name, score rows);
        with `tag` the rows also go to episodes.jsonl."""
        oracle = episode.run_oracle(garments, stages_for(category), sim_params(args),
                                    round_to=round_to(args))
        finals_by_name = {g.name: oracle["final"][b] for b, g in enumerate(garments)}
        rows = [episode.score(category, g, oracle["final"][b]) for b, g in enumerate(garments)]
        if tag is not None:
            for g, r in zip(garments, rows):
                episodes.write(json.dumps({**r, "garment": g.name, "category": category,
                                           "table": tag}) + "\n")
        return oracle, finals_by_name, rows

    def zero_shot_rows(category, plan):
        zs = zero_shot_garments(args, category, n)
        if not zs:
            return
        # The oracle on the same out-of-range shapes: what the heuristic fold itself
        # reaches there, so the loop's zero-shot row reads against its own bound.
        _, zs_finals, zrows = run_oracle(zs, category, tag="I-zero-shot-oracle")
        table1.append({"category": category, "set": TABLE1_SETS["I-zero-shot-oracle"],
                       **summarize(zrows)})
        rows = run(zs, category, plan, main_kw, "I-zero-shot", zs_finals, default_text[category])
        table1.append({"category": category, "set": TABLE1_SETS["I-zero-shot"],
                       **summarize(rows), "iou_with_oracle": rate([r["iou"] for r in rows])})

    def run_ablations(held, category, plan):
        for name, kw in ablations.items():
            rows = run(held, category, plan, kw, f"III-{name}")
            table3.append({"category": category, "method": name, **summarize(rows)})

    default_text = {c: join_steps([sample_instruction(t, 0, "seen") for t in stages_for(c)])
                    for c in CATS}
    table1, table2, table3, table4, table5 = [], [], [], [], []
    with_arm = (args.arm or args.arm_only or not args.quick) and not args.no_arm
    with_stages = not (args.no_stages or args.arm_only)
    n_stages = args.stage_garments if args.stage_garments is not None else (1 if args.quick else n)
    for c in tqdm(cats, desc="categories"):
        plan = list(stages_for(c))
        if args.zero_shot_only:  # (the held-out garments are not built)
            zero_shot_rows(c, plan)
            continue
        held = held_out_garments(args, c, n)
        if args.ablations_only:
            run_ablations(held, c, plan)
            continue
        oracle, oracle_finals, orows = run_oracle(held, c, tag="I-oracle")
        table1.append({"category": c, "set": TABLE1_SETS["I-oracle"], **summarize(orows)})
        if with_stages and n_stages > 0:
            table5 += stage_table(planner, held[:n_stages], c, plan, oracle, encoder or text_encoder,
                                  main_kw, args, episodes)
        if args.stages_only:
            continue
        rows = run(held, c, plan, main_kw,
                   "I-held-out", oracle_finals, default_text[c])
        by_garment = {r["garment"]: r for r in rows}
        table1.append({"category": c, "set": TABLE1_SETS["I-held-out"], **summarize(rows),
                       "iou_with_oracle": rate([r["iou"] for r in rows])})
        if with_arm:
            arm_rows = run(held, c, plan, {**main_kw,
                                           "robot": "arm"}, "IV-arm", oracle_finals, default_text[c])
            agree = [a["success"] == by_garment[a["garment"]]["success"] for a in arm_rows]
            table4.append({"category": c, "n": len(arm_rows),
                           "success_floating": rate([r["success"] for r in rows]),
                           "success_arm": rate([a["success"] for a in arm_rows]),
                           "agreement": rate(agree),
                           "rectangularity_arm": rate([a["rectangularity"] for a in arm_rows]),
                           "area_ratio_arm": rate([a["area_ratio"] for a in arm_rows]),
                           "unreachable_waypoints": rate([a["arm_unreachable"] for a in arm_rows]),
                           "grasps_skipped": rate([a["arm_grasps_skipped"] for a in arm_rows])})
        if args.arm_only:
            continue
        if not args.no_zero_shot:
            zero_shot_rows(c, plan)
        # Table II: the same garments, the instruction phrased with seen vs unseen
        # templates. The fold is a deterministic function of (garment, seed, matched
        # stages), so a garment whose instruction matches the default stages reuses its
        # Table I episode; another match is folded as matched; a refusal is a failure.
        for split in ("seen", "unseen") if text_encoder is not None else ():
            rows, matched = [], 0
            for j, g in enumerate(held):
                text = join_steps([sample_instruction(t, args.seed + j, split)
                                   for t in stages_for(c)])
                try:
                    m = match_instruction(text, category=c, encoder=text_encoder)
                except InstructionError as e:
                    rows.append({"rectangularity": 0.0, "area_ratio": 1.0, "success": False,
                                 "error": str(e)})
                    continue
                if list(m.task_ids) == plan:
                    matched += 1
                    rows.append(by_garment[g.name])
                else:
                    rows += run([g], c, list(m.task_ids), main_kw,
                                f"II-{split}", None, text)
            table2.append({"category": c, "phrasing": split, "matched_default_plan": matched,
                           **summarize(rows)})
        run_ablations(held, c, plan)
    if args.meshes and not (args.ablations_only or args.no_zero_shot):
        from mfjax.garments import load_garment
        for fn in sorted(os.listdir(args.meshes)):
            try:
                g = load_garment(os.path.join(args.meshes, fn))
            except ValueError as e:
                print(f"skip {fn}: {e}", file=sys.stderr)
                continue
            rows = run([g], g.category, list(stages_for(g.category)),
                       main_kw, "I-meshes")
            table1.append({"category": g.category, "set": f"mesh {fn}", **summarize(rows)})
    episodes.close()

    for name, rows in (("table1.csv", table1), ("table2.csv", table2), ("table3.csv", table3),
                       ("table4.csv", table4), ("table5.csv", table5)):
        write_csv(os.path.join(args.out, name), rows)

    text = "# mfjax evaluation\n\n"
    text += (f"Garments per category: {n}; seed {args.seed}; "
             f"{'quick (CPU) run' if args.quick else 'full run'}; "
             f"loop switches {loop_switches(args)}"
             + (f"; --set {main_set} (the main loop)" if main_set else "")
             + f"; main loop (Tables I, II, IV, V) {main_fields(main_kw)}"
             + f"; stretch pass {stretch_kernel.resolved(sim_params(args))}"
             + f"; {time.time() - t0:.0f} s.\n\n")
    if table1:
        text += "## Table I: categories\n\n" + markdown_table(table1, TABLE1_COLS)
    if not (args.ablations_only or args.zero_shot_only):
        text += "\n## Table II: seen vs unseen instruction phrasings\n\n" + markdown_table(
        table2, ["category", "phrasing", "n", "matched_default_plan", "rectangularity",
                 "area_ratio", "success"]) if table2 else (
        "" if args.stages_only or args.arm_only else "\n## Table II: skipped (no sentence encoder)\n")
    if table3:
        text += "\n## Table III: ablations\n\n" + markdown_table(table3, TABLE3_COLS)
    if table4:
        text += ("\n## Table IV: two xArm6 arms vs floating grippers (same garments)\n\n"
                 "agreement: the fraction of garments whose success is the same with the arms as "
                 "with the floating grippers; unreachable waypoints and skipped grasps are per "
                 "garment (means); success thresholds as in Table I.\n\n" + markdown_table(
                     table4, ["category", "n", "success_floating", "success_arm", "agreement",
                              "rectangularity_arm", "area_ratio_arm", "unreachable_waypoints",
                              "grasps_skipped"]))
    if table5:
        text += ("\n## Table V: per-stage execution vs ground truth (metres)\n\n"
                 "Each stage of the held-out garments starts from the oracle's state before "
                 "it. plan: the loop's first plan (CVAE, z at the prior mode) against the "
                 "oracle's frames 10 and 20 of the stage; exec: the closed loop's execution "
                 "of the stage, at frame 10's time (60 simulator steps: one to one with the "
                 "dataset's frames) and at its settled end (the loop re-plans every 10 "
                 "frames until its plan says done, then settles; 46 frames in all) against "
                 "the oracle's frame 20 (settled); L2 = mean per-point distance over the "
                 "2048 observed vertices, Chamfer symmetric; still: the error if nothing "
                 "moves. plans: plans the loop used (mean).\n\n" + markdown_table(
                     table5, ["category", "stage", "n", "plan_l2_frame10", "plan_l2_frame20",
                              "plan_chamfer_final", "exec_l2_frame10", "exec_l2_final",
                              "exec_chamfer_final", "still_l2_frame10", "still_l2_final",
                              "plans_used", "nonfinite"]))
    with open(os.path.join(args.out, "tables.md"), "w") as f:
        f.write(text)
    if finals:
        render.render_contact_sheet(finals, os.path.join(args.out, "final_states.png"), titles)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
