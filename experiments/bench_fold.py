"""Time the closed-loop fold after compilation: one garment, and batches of garments.

  python -m experiments.bench_fold [--category short-sleeve] [--batches 1 64] [--repeats 1]

Prints one JSON line per batch size with "device", "what": "closed_loop", the garments in
the batch, their (padded) vertex count, the stages, the first call's seconds (compilation
+ run), the median seconds of the repeated calls (the same garments, so nothing
recompiles) and garments folded per minute. The shipped checkpoints and the shipped loop
(`experiments.fold`'s: `cli.shipped_loop_fields`) are used unless --cvae/--contact/--set
name others; the instruction is the category's default stage order.
Goals (issue 8): a T-shirt's three-stage fold in <= 30 s on the 2-core CPU after
compilation; >= 100 garments per minute on one H100.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from mfjax.sim_options import STRETCH_KERNELS, STRETCH_SOLVERS


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.bench_fold", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--category", default="short-sleeve")
    p.add_argument("--batches", type=int, nargs="+", default=[1])
    p.add_argument("--repeats", type=int, default=1, help="timed calls after the first")
    p.add_argument("--resolution", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cvae")
    p.add_argument("--contact")
    p.add_argument("--embeddings", help=".npz of text embeddings (machines without MiniLM)")
    p.add_argument("--oracle", action="store_true", help="also time the heuristic oracle")
    p.add_argument("--regrasps", type=int, default=None,
                   help="LoopConfig.regrasps (default: LoopConfig's); under vmap a batch runs "
                        "a stage's second round when any of its garments needs one")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a LoopConfig field, e.g. --set replan_frames=10 (repeatable)")
    p.add_argument("--stretch-solver", choices=STRETCH_SOLVERS, default=None,
                   help="SimParams.stretch_solver (default: SimParams')")
    p.add_argument("--stretch-kernel", choices=STRETCH_KERNELS, default=None,
                   help="SimParams.stretch_kernel (default: SimParams', auto)")
    p.add_argument("--compile-cache", metavar="DIR",
                   help="persistent XLA compilation cache directory (reused across runs; "
                        "the first call's time then shows what compilation a rerun skips)")
    from experiments.gen_data import add_deterministic_flag
    add_deterministic_flag(p)
    p.add_argument("--profile", metavar="DIR",
                   help="also trace one more call with jax.profiler into DIR and add its "
                        "device time and top kernels to the line")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from experiments.gen_data import use_compile_cache, use_deterministic_ops
    use_deterministic_ops(args.deterministic)
    import jax
    use_compile_cache(args.compile_cache)
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig
    from mfjax.garments import CATEGORIES, sample_garments
    from mfjax.language import stages_for

    if args.category not in CATEGORIES:
        raise SystemExit(f"unknown category {args.category!r}; expected one of {CATEGORIES}")
    if args.repeats < 1 or min(args.batches) < 1:
        raise SystemExit("--repeats and --batches must be >= 1")
    from mfjax.control.cli import loop_overrides, shipped_loop_fields  # refused before the models load
    try:
        over = loop_overrides(args.set)
    except ValueError as e:
        raise SystemExit(str(e))
    encoder = None
    if args.embeddings:
        from mfjax.training.cvae import EmbeddingTable
        encoder = EmbeddingTable(args.embeddings)
    device = f"{jax.devices()[0].device_kind} x{len(jax.devices())}"
    planner = episode.load_planner(args.cvae, args.contact)
    task_ids = list(stages_for(args.category))
    stages = episode.stages_from_tasks(task_ids, encoder)
    if args.regrasps is not None:
        over["regrasps"] = args.regrasps
    # The shipped loop (experiments.fold's), unless --set names the fields it sets.
    over = {**shipped_loop_fields(over), **over}
    try:
        config = LoopConfig(**over).validate()
    except (TypeError, ValueError) as e:
        raise SystemExit(f"--set / --regrasps: {e}")
    from mfjax import sim
    from mfjax.sim import stretch_kernel
    chosen = (("stretch_solver", args.stretch_solver), ("stretch_kernel", args.stretch_kernel))
    sim_params = sim.SimParams(**{k: v for k, v in chosen if v})
    kernel = stretch_kernel.resolved(sim_params)
    for b in args.batches:
        garments = sample_garments(args.seed, args.category, b, resolution=args.resolution)
        t0 = time.perf_counter()
        # run_closed_loop returns host arrays, so each call's time includes its completion.
        episode.run_closed_loop(planner, garments, stages, seed=args.seed, config=config,
                                sim_params=sim_params)
        first = time.perf_counter() - t0
        times = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            episode.run_closed_loop(planner, garments, stages, seed=args.seed + 1 + r,
                                    config=config, sim_params=sim_params)
            times.append(time.perf_counter() - t0)
        sec = statistics.median(times)
        line = {"device": device, "what": "closed_loop", "category": args.category,
                "stages": task_ids, "garments": b,
                "vertices": int(max(g.num_vertices for g in garments)),
                "first_call_s": round(first, 2), "seconds": round(sec, 3),
                "seconds_per_garment": round(sec / b, 3),
                "garments_per_min": round(60.0 * b / sec, 1), "regrasps": config.regrasps,
                "loop_overrides": dict(over),
                "stretch_solver": sim_params.stretch_solver, "stretch_kernel": kernel,
                "deterministic": args.deterministic}
        if args.oracle:
            t0 = time.perf_counter()
            episode.run_oracle(garments, task_ids)
            line["oracle_first_call_s"] = round(time.perf_counter() - t0, 2)
            t0 = time.perf_counter()
            episode.run_oracle(garments, task_ids)
            line["oracle_seconds"] = round(time.perf_counter() - t0, 3)
        if args.profile:
            from experiments.bench_sim import profile_run
            t0 = time.perf_counter()
            line["profile"] = profile_run(
                lambda: episode.run_closed_loop(planner, garments, stages, seed=args.seed,
                                                config=config, sim_params=sim_params),
                (), f"{args.profile}/b{b}", top=25)
            # Wall seconds beside the device time: host-bound time shows as wall >> device.
            line["profile"]["wall_s"] = round(time.perf_counter() - t0, 2)
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
