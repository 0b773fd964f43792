"""Generate the folding dataset with the heuristic oracle, or validate one.

  python -m experiments.gen_data --out DIR [--garments-per-category N] [--seed S] [--batch B]
                                 [--resolution R] [--workers W] [--full-res]
                                 [--garments CAT=N,...] [--subtype-weights CAT:SUB=W,...]
  python -m experiments.gen_data --validate DIR

Default: MetaFold's 1210 garments in its proportions (666 no-sleeve, 121 short-sleeve,
146 long-sleeve, 277 pants), every stage of the default and the mirrored/reordered fold
sequences. A killed run started again with the same arguments resumes where it stopped;
the same seed gives byte-identical shards whatever the number of devices or processes.
Every local device is used (one shard of B garments per device at a time).

Several processes (one per host, or several on one host), each writing its share of the
shards (shard i -> process i % P) into one shared directory; process 0 writes the
manifest once every shard is there:

  python -m experiments.gen_data --out DIR ... --coordinator HOST0:PORT \\
      --num-processes P --process-id I

(or the environment variables MFJAX_COORDINATOR, MFJAX_NUM_PROCESSES, MFJAX_PROCESS_ID).
`--coordinator none` runs the processes as independent jobs (no `jax.distributed`) that
meet only through the shared directory. The bytes do not depend on P or on the devices.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from mfjax.sim_options import STRETCH_KERNELS


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.gen_data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="dataset directory (created; resumed if it exists)")
    p.add_argument("--validate", metavar="DIR", help="check a dataset and exit 0 only if sound")
    p.add_argument("--garments-per-category", type=int, default=None,
                   help="garments of each category (default: the paper's 666/121/146/277)")
    p.add_argument("--garments", default=None, metavar="CAT=N,...",
                   help="garments per category, e.g. 'no-sleeve=3,pants=1' (overrides "
                        "--garments-per-category and --categories)")
    p.add_argument("--subtype-weights", action="append", default=None, metavar="CAT:SUB=W,...",
                   help="replace a category's subtype mix, e.g. 'pants:shorts=4,trousers=1' "
                        "(subtypes left out weigh 0; repeat for other categories)")
    p.add_argument("--categories", default="no-sleeve,short-sleeve,long-sleeve,pants")
    p.add_argument("--resolution", type=int, default=2000, help="target vertices per garment")
    p.add_argument("--batch", type=int, default=16,
                   help="garments per shard, folded together on one device")
    p.add_argument("--variants", choices=("all", "default"), default="all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-every", type=int, default=5,
                   help="garment id divisible by this goes to the test split")
    p.add_argument("--frames", type=int, default=20, help="recorded frames per stage (+1)")
    p.add_argument("--steps-per-frame", type=int, default=6)
    p.add_argument("--num-points", type=int, default=2048,
                   help="points sampled per trajectory (the same vertex ids in every frame)")
    p.add_argument("--full-res", action="store_true",
                   help="also store every mesh vertex per frame (full_trajectory [F, V, 3], "
                        "zero-padded to the vertex capacity V, and num_vertices)")
    p.add_argument("--workers", type=int, default=None,
                   help="CPU processes for meshing/metrics/writing (default: 0 on a CPU-only "
                        "machine, else min(15, cores - 1))")
    p.add_argument("--max-shards", type=int, default=None,
                   help="stop after this many new shards (no manifest; for benchmarks)")
    p.add_argument("--coordinator", default=os.environ.get("MFJAX_COORDINATOR"),
                   help="HOST:PORT of process 0's jax.distributed service, for a multi-process "
                        "run ('none': independent processes, no jax.distributed)")
    p.add_argument("--num-processes", type=int,
                   default=int(os.environ.get("MFJAX_NUM_PROCESSES", "1")))
    p.add_argument("--process-id", type=int, default=int(os.environ.get("MFJAX_PROCESS_ID", "0")))
    p.add_argument("--wait-timeout", type=float, default=None,
                   help="seconds process 0 waits for the other processes' shards (default: forever)")
    p.add_argument("--compile-cache", default=None,
                   help="persistent XLA compilation cache directory (reused across runs)")
    # XLA by default: generation compiles a fold for every category's capacities and runs
    # each for only a few seconds a shard, so compilation is most of a GPU run, and the
    # fused kernel's is the longer (session 30: no shard in 330 s with it; session 31: the
    # first shard after 148 s with the XLA passes, then 29 trajectories/s).
    p.add_argument("--stretch-kernel", choices=STRETCH_KERNELS, default="xla",
                   help="SimParams.stretch_kernel: the Gauss-Seidel stretch sweeps as XLA "
                        "passes (xla, the default: they compile faster, and compilation is "
                        "most of a generation run), as one fused Pallas kernel (pallas), or "
                        "the kernel on GPUs only (auto); the two agree to rounding, so shards "
                        "made with one and the other are not byte-identical")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def use_compile_cache(path: str | None) -> None:
    """Turns on JAX's persistent compilation cache in `path` (every compilation kept, so a
    second run of the same programs, in this process or another, skips XLA)."""
    if path:
        import jax
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


DETERMINISTIC_OPS_FLAG = "--xla_gpu_deterministic_ops=true"


def use_deterministic_ops(on: bool) -> None:
    """With `on`, asks XLA for deterministic GPU kernels (`--xla_gpu_deterministic_ops`,
    added to XLA_FLAGS), so that two processes of one program give the same numbers. On a
    GPU the closed loop otherwise differs between processes garment by garment (session
    43, H200, one loop on 32 zero-shot pants in two processes: 0 of 32 final states alike
    and 24 against 23 folded; with the flag 32 of 32 alike), at a cost: that loop ran about
    2.5x slower. The CPU is deterministic either way. XLA reads its flags when JAX starts
    its backend, so this must run before the first computation."""
    if not on:
        return
    try:
        from jax._src import xla_bridge
        started = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # (a private API: if it moves, skip the check)
        started = False
    if started:
        raise RuntimeError("deterministic GPU ops must be asked for before JAX's first "
                           "computation (XLA reads XLA_FLAGS once, when its backend starts); "
                           f"set XLA_FLAGS={DETERMINISTIC_OPS_FLAG} instead")
    flags = os.environ.get("XLA_FLAGS", "").split()
    if DETERMINISTIC_OPS_FLAG not in flags:
        os.environ["XLA_FLAGS"] = " ".join(flags + [DETERMINISTIC_OPS_FLAG])


def add_deterministic_flag(p) -> None:
    """--deterministic (see `use_deterministic_ops`)."""
    p.add_argument("--deterministic", action="store_true",
                   help="deterministic GPU kernels (XLA --xla_gpu_deterministic_ops): two "
                        "processes then give the same numbers, at about 2.5x the closed "
                        "loop's GPU time; the CPU is deterministic without it")


def parse_garments(args) -> dict:
    """Garments per category from --garments, or --categories and --garments-per-category."""
    from mfjax.folding.generate import PAPER_GARMENTS
    from mfjax.garments.garment import CATEGORIES
    if args.garments:
        out = {}
        for item in args.garments.split(","):
            cat, sep, n = item.strip().partition("=")
            if not sep or not n.strip().isdigit():
                raise ValueError(f"--garments: expected CATEGORY=N, got {item.strip()!r}")
            out[cat.strip()] = int(n)
    else:
        cats = [c.strip() for c in args.categories.split(",") if c.strip()]
        n = args.garments_per_category
        out = {c: (PAPER_GARMENTS.get(c, 0) if n is None else n) for c in cats}
    for c in out:
        if c not in CATEGORIES:
            raise ValueError(f"unknown category {c!r}; expected one of {CATEGORIES}")
    return out


def parse_subtype_weights(items) -> dict:
    """{category: {subtype: weight}} from --subtype-weights 'CAT:SUB=W,SUB=W' (repeatable)."""
    out = {}
    for item in items or ():
        cat, sep, rest = item.partition(":")
        if not sep or not rest.strip():
            raise ValueError(f"--subtype-weights: expected CATEGORY:SUBTYPE=W,..., got {item!r}")
        weights = {}
        for pair in rest.split(","):
            st, eq, w = pair.strip().partition("=")
            try:
                if not eq:
                    raise ValueError
                weights[st.strip()] = float(w)
            except ValueError:
                raise ValueError(f"--subtype-weights: expected SUBTYPE=W, got {pair.strip()!r} "
                                 f"in {item!r}") from None
        if cat.strip() in out:
            raise ValueError(f"--subtype-weights: category {cat.strip()!r} given twice")
        out[cat.strip()] = weights
    return out


def validate(path: str) -> int:
    from mfjax.dataset import load_manifest, validate_dataset
    problems = validate_dataset(path)
    if problems:
        for pr in problems:
            print(f"problem: {pr}")
        print(f"{path}: {len(problems)} problem(s)")
        return 1
    m = load_manifest(path)
    print(json.dumps({"dataset": path, "sound": True, "num_records": m["num_records"],
                      "num_records_per_split": m.get("num_records_per_split"),
                      "num_records_per_category": m.get("num_records_per_category")}))
    return 0


def dataset_summary(path: str) -> dict:
    """Oracle success per category and size on disk of a finalized dataset."""
    import numpy as np

    from mfjax.dataset import TrajectoryDataset
    ds = TrajectoryDataset(path, split="all")
    ok = ds.field("success")
    per = {}
    for c in sorted(set(ds.category.tolist())):
        m = ds.category == c
        per[c] = {"records": int(m.sum()), "success": round(float(ok[m].mean()), 4)}
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)
    return {"success_per_category": per, "success": round(float(np.mean(ok)), 4) if len(ok) else None,
            "bytes_on_disk": int(size)}


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.validate:
        return validate(args.validate)
    if not args.out:
        print("gen_data: give --out DIR (or --validate DIR)", file=sys.stderr)
        return 2
    if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
        print(f"gen_data: need 0 <= --process-id < --num-processes, got {args.process_id}/"
              f"{args.num_processes}", file=sys.stderr)
        return 2
    import jax
    use_compile_cache(args.compile_cache)
    if args.num_processes > 1:
        if not args.coordinator:
            print("gen_data: --num-processes > 1 needs --coordinator HOST:PORT (or 'none' for "
                  "independent jobs that meet only through the shared directory)", file=sys.stderr)
            return 2
        if args.coordinator.lower() != "none":
            jax.distributed.initialize(coordinator_address=args.coordinator,
                                       num_processes=args.num_processes,
                                       process_id=args.process_id)

    from mfjax.folding import generate as gen

    try:
        garments = parse_garments(args)
        subtype_weights = parse_subtype_weights(args.subtype_weights)
    except ValueError as e:
        print(f"gen_data: {e}", file=sys.stderr)
        return 2
    try:
        config = gen.GenConfig(garments=garments, resolution=args.resolution, batch=args.batch,
                               variants=args.variants, seed=args.seed, test_every=args.test_every,
                               frames=args.frames, steps_per_frame=args.steps_per_frame,
                               num_points=args.num_points, full_res=args.full_res,
                               subtype_weights=subtype_weights)
    except ValueError as e:
        print(f"gen_data: {e}", file=sys.stderr)
        return 2
    workers = args.workers
    if workers is None:
        accel = jax.local_devices()[0].platform != "cpu"
        workers = min(15, (os.cpu_count() or 1) - 1) if accel else 0
    from mfjax import sim
    from mfjax.sim import stretch_kernel
    sim_params = sim.SimParams(stretch_kernel=args.stretch_kernel)
    pid, nproc = args.process_id, args.num_processes
    print(json.dumps({"out": args.out, "process": pid, "num_processes": nproc,
                      "shards": len(gen.plan_shards(config)),
                      "trajectories": gen.num_trajectories(config), "workers": workers,
                      "devices": [str(d) for d in jax.local_devices()],
                      "stretch_kernel": stretch_kernel.resolved(sim_params)}), flush=True)
    t0 = time.time()
    try:
        summary = gen.generate_dataset(config, args.out, sim_params=sim_params,
                                       process_index=pid, process_count=nproc,
                                       workers=workers, max_shards=args.max_shards,
                                       progress=not args.no_progress)
    except ValueError as e:  # e.g. the directory holds a dataset of another config
        print(f"gen_data: {e}", file=sys.stderr)
        return 2
    report = {"process": pid, "shards_mine": summary["shards"], "shards_made": summary["to_do"],
              "trajectories_made": summary["made"], **summary["stats"],
              "seconds": round(summary["seconds"], 1),
              "timings_s": {k: round(v, 1) for k, v in summary["timings"].items()},
              "collision_capacities": summary["collision_capacities"],
              "trajectories_per_s": round(summary["made"] / max(summary["seconds"], 1e-9), 3)}
    print(json.dumps(report), flush=True)
    if args.max_shards is not None:
        if gen.missing_shards(config, args.out):
            print(json.dumps({"stopped_after_shards": args.max_shards, "manifest": False}))
            return 0
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if pid != 0:  # stay up until every shard is there (the coordinator outlives the others)
        try:
            gen.wait_for_shards(config, args.out, wait_timeout=args.wait_timeout, log=log)
        except TimeoutError as e:
            print(f"gen_data: {e}", file=sys.stderr)
            return 1
        return 0
    try:
        manifest = gen.finalize_dataset(config, args.out, wait_timeout=args.wait_timeout, log=log)
    except (TimeoutError, ValueError) as e:
        print(f"gen_data: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"out": args.out, "num_records": manifest["num_records"],
                      "num_records_per_split": manifest.get("num_records_per_split"),
                      **dataset_summary(args.out),
                      "seconds": round(time.time() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
