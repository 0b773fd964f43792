"""Dataset-generation throughput: JSON lines with the device, the sizes and trajectories/s.

  python -m experiments.bench_gen [--garments-per-category N | --garments CAT=N,... | --paper]
                                  [--resolution R] [--batch B[,B2..]] [--devices N[,N2..]]
                                  [--variants all|default] [--workers W] [--oracle-report]

Runs the real generator (`mfjax.folding.generate.generate_dataset`: meshing, folding on
every local device, metrics, checksummed shards) into a temporary directory and prints one
JSON line: device kind and count, garments, resolution, batch, trajectories, wall seconds,
compile seconds (XLA tracing + lowering + backend compile, from `jax.monitoring`; compiles
block the pipeline, so they are part of the wall time), trajectories/s with and without
the compile time, where the time went (waiting for meshing, folding, waiting for metrics
and writing), the estimated time for the paper-size dataset (3376 trajectories) and the
machine's load average (the CPU box is shared). `--paper` uses MetaFold's 1210 garments.
Comma lists of batches / device counts print one line each (the same garments).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

PAPER_TRAJECTORIES = 3376
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.bench_gen", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--garments-per-category", type=int, default=8)
    p.add_argument("--paper", action="store_true", help="MetaFold's 666/121/146/277 garments")
    p.add_argument("--categories", default="no-sleeve,short-sleeve,long-sleeve,pants")
    p.add_argument("--garments", default=None, metavar="CAT=N,...",
                   help="garments per category, e.g. 'no-sleeve=8,pants=3' (overrides the above)")
    p.add_argument("--resolution", type=int, default=2000)
    p.add_argument("--batch", default="16", help="garments per shard; a comma list runs each")
    p.add_argument("--variants", choices=("all", "default"), default="all")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--steps-per-frame", type=int, default=6)
    p.add_argument("--num-points", type=int, default=2048,
                   help="points sampled per trajectory (the same vertex ids in every frame)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="host worker processes (default: as gen_data)")
    p.add_argument("--devices", default=None,
                   help="use the first N local devices (default: all); a comma list (e.g. "
                        "1,8) runs each, for the scaling efficiency")
    p.add_argument("--keep", default=None, help="write the dataset here instead of a temp dir")
    p.add_argument("--compile-cache", default=None)
    p.add_argument("--oracle-report", action="store_true",
                   help="also print one JSON line per run with the oracle's success per "
                        "category and per fold sequence, and the rectangularity / area-ratio "
                        "quartiles and failure causes (from the dataset's sampled points)")
    return p.parse_args(argv)


def _ints(text: str, name: str) -> list[int]:
    try:
        vals = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"bench_gen: {name} must be an integer or a comma list, got {text!r}")
    if not vals or min(vals) < 1:
        raise SystemExit(f"bench_gen: {name} must be >= 1, got {text!r}")
    return vals


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    from jax import monitoring

    from experiments.gen_data import use_compile_cache
    use_compile_cache(args.compile_cache)
    compile_s = {"total": 0.0, "backend": 0.0}

    def listener(event, duration, **_):
        if event in _COMPILE_EVENTS:
            compile_s["total"] += duration
            if event.endswith("backend_compile_duration"):
                compile_s["backend"] += duration
    monitoring.register_event_duration_secs_listener(listener)

    from experiments.gen_data import parse_garments
    from mfjax.folding import generate as gen
    if args.paper:
        args.garments, args.garments_per_category = None, None
    garments = parse_garments(args)
    local = jax.local_devices()
    device_counts = [len(local)] if args.devices is None else _ints(args.devices, "--devices")
    if max(device_counts) > len(local):
        print(f"bench_gen: --devices must be in 1..{len(local)}", file=sys.stderr)
        return 2
    accel = local[0].platform != "cpu"
    workers = args.workers if args.workers is not None else (
        min(15, (os.cpu_count() or 1) - 1) if accel else 0)
    for nd in device_counts:
        for batch in _ints(args.batch, "--batch"):
            config = gen.GenConfig(garments=garments, resolution=args.resolution, batch=batch,
                                   variants=args.variants, seed=args.seed, frames=args.frames,
                                   steps_per_frame=args.steps_per_frame,
                                   num_points=args.num_points)
            report = [] if args.oracle_report else None
            line = run_one(gen, config, local[:nd], workers, args.keep, compile_s, report)
            print(json.dumps(line), flush=True)
            if report:
                print(json.dumps(report[0]), flush=True)
    return 0


def oracle_report(root: str) -> dict:
    """The oracle's quality in a finalized dataset, per category and per fold sequence.

    A sequence is a run of records of one garment starting at stage 0. Its success is the
    records' `success` flag (the generator's `metrics.success` on every mesh vertex); the
    rectangularity and area ratio quoted here are recomputed from the sampled points
    (first frame of stage 0 vs last frame of the last stage), to say why folds fail.
    """
    import numpy as np

    from mfjax import metrics
    from mfjax.dataset import TrajectoryDataset
    ds = TrajectoryDataset(root, split="all")
    r = ds.get(np.arange(len(ds)), fields=["stage", "garment_id", "success", "category",
                                           "task_id"])
    seqs, cur = [], None
    for j in range(len(ds)):
        if int(r["stage"][j]) == 0 or cur is None or int(r["garment_id"][j]) != cur["g"]:
            cur = {"g": int(r["garment_id"][j]), "rows": []}
            seqs.append(cur)
        cur["rows"].append(j)
    per: dict = {}
    for sq in seqs:
        first, last = sq["rows"][0], sq["rows"][-1]
        cat = str(r["category"][first])
        name = ",".join(str(r["task_id"][j]).split("/")[1] for j in sq["rows"])
        a = ds.get(first, fields=["trajectory"])["trajectory"][0]
        b = ds.get(last, fields=["trajectory"])["trajectory"][-1]
        m = metrics.fold_metrics(cat, a, b)
        e = per.setdefault(cat, {"ok": [], "rect": [], "area": [], "by": {}})
        e["ok"].append(bool(r["success"][first]))
        e["rect"].append(m["rectangularity"])
        e["area"].append(m["area_ratio"])
        e["by"].setdefault(name, []).append(bool(r["success"][first]))
    out = {}
    for cat, e in sorted(per.items()):
        th = metrics.SUCCESS_THRESHOLDS[cat]
        rect, area = np.asarray(e["rect"]), np.asarray(e["area"])
        q = lambda x: [round(float(v), 3) for v in np.quantile(x, [0.0, 0.25, 0.5, 0.75, 1.0])]  # noqa: E731
        out[cat] = {"sequences": len(e["ok"]), "success": round(float(np.mean(e["ok"])), 4),
                    "by_sequence": {k: {"n": len(v), "success": round(float(np.mean(v)), 4)}
                                    for k, v in sorted(e["by"].items())},
                    "rectangularity_quartiles": q(rect), "area_ratio_quartiles": q(area),
                    "points_fail_rectangularity": int(np.sum(rect < th["min_rectangularity"])),
                    "points_fail_area_ratio": int(np.sum(area > th["max_area_ratio"])),
                    "thresholds": dict(th)}
    return {"bench": "oracle", "per_category": out,
            "criterion": "success = rectangularity >= min_rectangularity and area_ratio <= "
                         "max_area_ratio (mfjax.metrics.SUCCESS_THRESHOLDS), whole sequence"}


def run_one(gen, config, devices, workers, keep, compile_s, report=None) -> dict:
    """One generation into a temporary directory (or `keep`); the JSON line's fields.
    With a list `report`, the dataset's `oracle_report` (plus device and config) is
    appended to it."""
    import jax
    compile_s["total"] = compile_s["backend"] = 0.0
    root = keep or tempfile.mkdtemp(prefix="mfjax-bench-gen-")
    if keep:
        root = os.path.join(keep, f"d{len(devices)}-b{config.batch}")
    load0 = os.getloadavg()
    try:
        t0 = time.time()
        summary = gen.generate_dataset(config, root, workers=workers, progress=False,
                                       devices=devices)
        manifest = gen.finalize_dataset(config, root, wait_timeout=0)
        wall = time.time() - t0
        size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)
        if report is not None:
            report.append({**oracle_report(root), "device_kind": devices[0].device_kind,
                           "resolution": config.resolution, "variants": config.variants,
                           "seed": config.seed})
    finally:
        if not keep:
            shutil.rmtree(root, ignore_errors=True)
    n = summary["made"]
    st = summary["stats"]
    run_s = max(wall - compile_s["total"], 1e-9)
    garments = config.to_json()["garments"]
    return {
        "bench": "gen_data",
        "device_kind": devices[0].device_kind, "platform": devices[0].platform,
        "num_devices": len(devices), "jax": jax.__version__,
        "garments": {c: n_ for c, n_ in garments.items() if n_},
        "num_garments": sum(garments.values()),
        "resolution": config.resolution, "batch": config.batch, "variants": config.variants,
        "frames_per_stage": config.frames + 1, "steps_per_frame": config.steps_per_frame,
        "shards": summary["to_do"], "trajectories": n, "records_in_manifest": manifest["num_records"],
        "success": st["success"], "unstable": st["unstable"],
        "dropped_nonfinite": st["dropped_nonfinite"], "capacity_retries": st["retries"],
        "wall_s": round(wall, 2), "compile_s": round(compile_s["total"], 2),
        "backend_compile_s": round(compile_s["backend"], 2),
        "trajectories_per_s": round(n / max(wall, 1e-9), 3),
        "trajectories_per_s_excl_compile": round(n / run_s, 3),
        "timings_s": {k: round(v, 2) for k, v in summary["timings"].items()},
        "paper_size_estimate_s": round(compile_s["total"] + PAPER_TRAJECTORIES * run_s / max(n, 1), 1),
        "bytes_on_disk": int(size), "bytes_per_trajectory": int(size / max(n, 1)),
        "workers": workers, "cpu_count": os.cpu_count(),
        "load_avg_before": [round(x, 2) for x in load0],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }


if __name__ == "__main__":
    sys.exit(main())
