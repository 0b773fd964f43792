"""Speed and memory of the learned models; one JSON line per measurement.

  python -m experiments.bench_models [--models base,base-allpoints] [--batch-sizes 8,32,64]
                                     [--infer-batches 1,1024] [--what cvae_train,cvae_infer]

Every line has "device" (device kind and count), "what" and the measurement. Compile time
is timed apart from the run (`lower().compile()`), runs end in `block_until_ready`.
Random inputs (as MetaFold's speed numbers in DESIGN.md). Peak memory is the device's
`memory_stats()["peak_bytes_in_use"]` where the backend reports it (GPU), else null; it
is cumulative over the process, so measurements run from small to large.

To add a benchmark (e.g. the contact model's "ensemble"), write a function
`bench_x(args) -> Iterator[dict]` and register it in `BENCHES`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np


def device_info() -> str:
    d = jax.devices()
    return f"{d[0].device_kind} x{len(d)}"


def peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats
        return None
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


def emit(record: dict) -> None:
    print(json.dumps({"device": device_info(), **record}), flush=True)


def timed(fn: Callable, *args, repeats: int = 10) -> tuple[float, float]:
    """(compile seconds, mean run seconds) of jitted `fn` on `args`."""
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(*args))  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        out = compiled(*args)
    jax.block_until_ready(out)
    return compile_s, (time.perf_counter() - t) / repeats


def _random_trajectories(r: int, n: int, m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p0 = np.concatenate([rng.uniform(-0.3, 0.3, (r, 1, n, 2)),
                         np.full((r, 1, n, 1), 0.002)], -1)
    drift = rng.normal(0, 0.01, (r, m, 1, 3)).cumsum(1)
    return (p0 + drift + rng.normal(0, 1e-3, (r, m, n, 3))).astype(np.float32)


def bench_cvae_train(args) -> Iterator[dict]:
    from mfjax.models.trajectory_cvae import num_params
    from mfjax.training import cvae
    for name in args.models:
        mc = _config(name, args)
        for b in args.batch_sizes:
            tc = cvae.TrainConfig(steps=1000, batch_size=b)
            r = 2 * b
            traj = _random_trajectories(r, mc.num_points, mc.num_frames)
            emb = np.random.default_rng(1).normal(size=(4, mc.text_dim)).astype(np.float32)
            pool = cvae.TextPool(emb, np.arange(4, dtype=np.int32)[None].repeat(1, 0),
                                 np.array([4], np.int32), np.zeros(r, np.int32), ["x"] * 4)
            tr = cvae.make_trainer(mc, tc, traj, pool)
            state = cvae.init_state(tr)
            t = time.perf_counter()
            state, terms = tr.step(state, 0)
            jax.block_until_ready(terms["loss"])
            compile_s = time.perf_counter() - t
            for s in range(1, 3):
                state, terms = tr.step(state, s)
            jax.block_until_ready(terms["loss"])
            t = time.perf_counter()
            for s in range(3, 3 + args.train_steps):
                state, terms = tr.step(state, s)
            jax.block_until_ready(terms["loss"])
            dt = (time.perf_counter() - t) / args.train_steps
            yield {"what": "cvae_train", "model": name, "batch_size": b,
                   "num_points": mc.num_points, "num_params": num_params(state.params),
                   "steps_per_s": 1 / dt, "samples_per_s": b / dt,
                   "first_step_s": compile_s, "loss": float(terms["loss"]),
                   "peak_bytes": peak_bytes()}
            del tr, state


def bench_cvae_infer(args) -> Iterator[dict]:
    from mfjax.models.trajectory_cvae import init_params, sample_trajectory
    for name in args.models:
        mc = _config(name, args)
        params = jax.jit(init_params, static_argnums=0)(mc, jax.random.key(0))
        for b in args.infer_batches:
            pts = jnp.asarray(_random_trajectories(b, mc.num_points, 1)[:, 0])
            txt = jnp.ones((b, mc.text_dim))
            keys = jax.random.split(jax.random.key(0), b)
            one = lambda p, x, t, k: sample_trajectory(p, mc, x, t, k)
            if args.infer_chunk and b > args.infer_chunk:
                f = jax.jit(lambda p, x, t, k: jax.lax.map(
                    lambda a: one(p, *a), (x, t, k), batch_size=args.infer_chunk))
            else:
                f = jax.jit(jax.vmap(one, (None, 0, 0, 0)))
            compile_s, run_s = timed(f, params, pts, txt, keys, repeats=args.repeats)
            yield {"what": "cvae_infer", "model": name, "garments": b,
                   "num_points": mc.num_points, "latency_ms": 1e3 * run_s,
                   "garments_per_s": b / run_s, "compile_s": compile_s,
                   "chunk": args.infer_chunk if args.infer_chunk and b > args.infer_chunk else None,
                   "peak_bytes": peak_bytes()}


def bench_fps(args) -> Iterator[dict]:
    from mfjax.models.pointnet2 import ball_query, farthest_point_sample
    for b in args.batch_sizes:
        pts = jnp.asarray(_random_trajectories(b, 2048, 1)[:, 0])
        keys = jax.random.split(jax.random.key(0), b)
        f = jax.jit(jax.vmap(lambda x, k: farthest_point_sample(x, 512, k)))
        c, r = timed(f, pts, keys, repeats=args.repeats)
        yield {"what": "fps", "batch_size": b, "num_points": 2048, "num_samples": 512,
               "latency_ms": 1e3 * r, "compile_s": c}
        g = jax.jit(jax.vmap(lambda x: ball_query(x, x[:512], 0.1, 32)))
        c, r = timed(g, pts, repeats=args.repeats)
        yield {"what": "ball_query", "batch_size": b, "num_points": 2048, "centers": 512,
               "k": 32, "latency_ms": 1e3 * r, "compile_s": c}


def bench_ensemble(args) -> Iterator[dict]:
    """The contact model's 160-sample ensemble + selection on 2048 points (issue 7)."""
    from mfjax.control.closed_loop import LoopConfig
    from mfjax.control.contact import benchmark_ensemble
    # The closed loop's selection (its two-pass motion gate included).
    rec = benchmark_ensemble(repeats=args.repeats, selection=LoopConfig().selection(2048))
    rec.pop("device", None)  # emit() adds the device line of this script
    yield rec


BENCHES: dict[str, Callable] = {
    "ensemble": bench_ensemble,
    "fps": bench_fps,
    "cvae_train": bench_cvae_train,
    "cvae_infer": bench_cvae_infer,
}


def _config(name: str, args):
    import dataclasses

    from experiments.train_cvae import PRESETS
    mc = PRESETS[name]
    if args.dtype:
        mc = dataclasses.replace(mc, dtype=args.dtype)
    if args.attention:
        mc = dataclasses.replace(mc, attention=args.attention)
    return mc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--what", default="fps,cvae_train,cvae_infer",
                   help=f"comma list of {sorted(BENCHES)}")
    p.add_argument("--models", default="base", help="comma list of train_cvae presets")
    p.add_argument("--batch-sizes", default="8,32,64")
    p.add_argument("--infer-batches", default="1,1024")
    p.add_argument("--infer-chunk", type=int, default=0,
                   help="run large inference batches as lax.map over chunks of this size")
    p.add_argument("--train-steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--dtype", choices=["float32", "bfloat16"])
    p.add_argument("--attention", choices=["xla", "cudnn"])
    args = p.parse_args(argv)
    args.models = [m for m in args.models.split(",") if m]
    args.batch_sizes = [int(x) for x in args.batch_sizes.split(",") if x]
    args.infer_batches = [int(x) for x in args.infer_batches.split(",") if x]
    for what in args.what.split(","):
        if what not in BENCHES:
            raise SystemExit(f"unknown benchmark {what!r}; choose from {sorted(BENCHES)}")
        for rec in BENCHES[what](args):
            emit(rec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
