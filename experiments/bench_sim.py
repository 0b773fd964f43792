"""Benchmark of the XPBD cloth simulator (and, with --vs-mujoco, MuJoCo C flexcomp).

  python -m experiments.bench_sim [--batch B ...] [--vs-mujoco] [--quick] [--garments]
  python -m experiments.bench_sim --oracle 8 [--solvers jacobi,gauss_seidel]
  python -m experiments.bench_sim --batch 1024 --steps 4 --profile DIR   # kernel breakdown

Prints one JSON object per line: device kind, batch, vertices per garment, substeps,
iterations, self-collision on/off, compile seconds (apart from the run), simulated
seconds per wall-clock second per garment, vertex-substeps/s for the batch. The workload
is a two-layer garment dropped from 5 cm onto the table (contacts, layers, friction).
The self-collision lines also give the neighbour-list builds per step and garment (the
list is rebuilt only when needed; on a GPU the batch is rebuilt when any garment needs
it, so more often than this per-garment count) and the neighbour slots in use.

Issue goals: CPU, batch 16 with self-collision >= 3x MuJoCo C (`vs_mujoco` reads it per
garment, `vs_mujoco_throughput` for the whole batch); one H100, >= 1e9 vertex-substeps/s
with self-collision at batch >= 1024:  python -m experiments.bench_sim --batch 1024 --steps 20
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mfjax import sim
from mfjax.sim import stretch_kernel
from mfjax.sim_options import STRETCH_KERNELS, STRETCH_SOLVERS


def _meshes(n_garments: int, use_garments: bool, side: int):
  if use_garments:
    from mfjax.garments import sample_garments
    gs = sample_garments(0, "short-sleeve", n_garments, resolution=2000)
    return [(g.vertices, g.faces) for g in gs]
  v, f, _ = sim.two_layer_cloth(side, side, 0.02)
  return [(v, f)] * n_garments


def bench_ours(batch: int, steps: int, self_collision: bool, use_garments: bool, side: int,
               params: sim.SimParams, distinct: int = 16, profile: str | None = None,
               vertex_capacity: int | None = None):
  base = _meshes(min(batch, distinct), use_garments, side)
  kernel = stretch_kernel.resolved(params)
  # The largest garment's vertex count by default: with the kernel, padding its inputs to
  # a power of two every substep was cheaper than a power-of-two capacity for the whole
  # step (1984 vertices: 1.19e9 against 1.12e9 vertex-substeps/s at a capacity of 2048,
  # batch 1024, one run [H100]). Padded vertices are not counted below.
  model, mask = sim.build_batch(base, params, vertex_capacity=vertex_capacity)
  reps = -(-batch // len(base))
  model = jax.tree.map(lambda a: jnp.concatenate([a] * reps)[:batch], model)
  lift = np.array([0, 0, 0.05], np.float32)
  x0 = model.rest_positions + lift
  ctrl = sim.Control(jnp.zeros((steps, 2, 3)), jnp.zeros((steps, 2), bool))
  init = jax.jit(jax.vmap(lambda m, x: sim.init(m, x, separate_iterations=20 if self_collision else 0)))
  state = init(model, x0)
  run = jax.jit(jax.vmap(lambda m, s, c: sim.rollout(m, s, c, record_every=steps,
                                                     self_collision=self_collision),
                         in_axes=(0, 0, None)))
  t0 = time.perf_counter()
  compiled = run.lower(model, state, ctrl).compile()
  compile_s = time.perf_counter() - t0
  out = compiled(model, state, ctrl)
  jax.block_until_ready(out)
  t0 = time.perf_counter()
  out = compiled(model, state, ctrl)
  jax.block_until_ready(out)
  wall = time.perf_counter() - t0
  s, _ = out
  v = int(np.max(np.asarray(model.num_vertices)))
  sim_s = steps * float(params.dt)
  bits = np.bitwise_or.reduce(np.asarray(s.error_bits))
  # Neighbour-list builds per step (the list is rebuilt only when the vertices moved
  # enough; at most substeps / collision_every) and the neighbour slots in use at the end.
  builds = float(np.mean(np.asarray(s.neighbour_builds) - np.asarray(state.neighbour_builds)))
  slots = int(np.max(np.sum(np.any(np.asarray(s.collision_mask), axis=-1), axis=-1)))
  rec = dict(
      sim="mfjax-xpbd", device=jax.devices()[0].device_kind, batch=batch, vertices=v,
      substeps=params.substeps, iterations=params.iterations, self_collision=self_collision,
      stretch_solver=params.stretch_solver, stretch_kernel=kernel,
      compile_s=round(compile_s, 2), wall_s=round(wall, 3), steps=steps,
      sim_s_per_wall_s_per_garment=round(sim_s / wall, 4),
      vertex_substeps_per_s=float(f"{batch * v * steps * params.substeps / wall:.4g}"),
      neighbour_builds_per_step=round(builds / steps, 3) if self_collision else None,
      max_builds_per_step=params.substeps // params.collision_every,
      neighbour_slots_used=slots if self_collision else None,
      neighbour_capacity=int(model.neighbour_capacity),
      vertex_capacity=int(model.vertex_capacity),
      error_bits=sim.describe_errors(int(bits)))
  if profile:
    rec["profile"] = profile_run(
        compiled, (model, s, ctrl),
        f"{profile}/b{batch}_sc{int(self_collision)}_{params.stretch_solver}_"
        f"{kernel}")
  return rec


def kernel_summary(trace_events: list, top: int = 40) -> dict:
  """Device time per kernel of a Chrome / perfetto trace (the `traceEvents` list).

  Sums the durations of complete events ("ph": "X") on processes whose name contains
  "/device:" (the accelerator's streams in a `jax.profiler` trace; host threads are left
  out). Returns {"device_ms": total, "launches": count, "kernels": [[name, ms, count],
  ...]} with the `top` kernels by total time, largest first.
  """
  names = {e["pid"]: e.get("args", {}).get("name", "") for e in trace_events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  total, count = collections.Counter(), collections.Counter()
  for e in trace_events:
    if e.get("ph") == "X" and "/device:" in names.get(e.get("pid"), ""):
      total[e["name"]] += float(e.get("dur", 0.0))
      count[e["name"]] += 1
  return {"device_ms": round(sum(total.values()) / 1e3, 3), "launches": sum(count.values()),
          "kernels": [[n, round(t / 1e3, 3), count[n]] for n, t in total.most_common(top)]}


def profile_run(run, args, trace_dir: str, top: int = 40) -> dict:
  """Runs the compiled `run(*args)` once under `jax.profiler.trace` into `trace_dir`
  and summarises its perfetto trace (`kernel_summary`, its `top` kernels)."""
  with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
    jax.block_until_ready(run(*args))
  files = sorted(glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True))
  if not files:
    raise RuntimeError(f"no perfetto trace written under {trace_dir}")
  with gzip.open(files[-1]) as f:
    trace = json.load(f)
  return kernel_summary(trace["traceEvents"] if isinstance(trace, dict) else trace, top=top)


def bench_mujoco(num_vertices: int, selfcollide: bool, seconds: float):
  try:
    import mujoco
  except ImportError:
    return None
  n = int(round(np.sqrt(num_vertices)))
  xml = f"""<mujoco><option timestep="0.002"/>
  <worldbody><geom type="plane" size="2 2 0.1"/>
  <flexcomp name="cloth" type="grid" count="{n} {n} 1" spacing="0.02 0.02 0.02" pos="0 0 0.05"
            radius="0.004" dim="2" mass="0.3">
    <contact selfcollide="{'auto' if selfcollide else 'none'}" condim="3" solref="0.01 1"
             solimp=".95 .99 .0001"/>
    <elasticity young="5e3" poisson="0.2" thickness="0.002" damping="0.001"/>
    <edge equality="false"/>
  </flexcomp></worldbody></mujoco>"""
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  for _ in range(5):
    mujoco.mj_step(m, d)
  k = 0
  t0 = time.perf_counter()
  while time.perf_counter() - t0 < seconds:
    mujoco.mj_step(m, d)
    k += 1
  wall = time.perf_counter() - t0
  z = d.flexvert_xpos[:, 2]
  return dict(sim="mujoco-flexcomp", device="cpu", batch=1, vertices=int(m.nflexvert),
              timestep=m.opt.timestep, self_collision=selfcollide, steps=k,
              sim_s_per_wall_s_per_garment=round(k * m.opt.timestep / wall, 4),
              vertex_steps_per_s=float(f"{k * m.nflexvert / wall:.4g}"),
              stable=bool(np.all(np.isfinite(z)) and z.min() > -0.02 and z.max() < 0.2))


def oracle_success(per_category: int, solvers, resolution: int, seed: int = 0):
  """Oracle fold success (default sequences) per category for each stretch solver.

  The same garments (seed, resolution) are folded by `fold_sequence_host` under each
  solver and judged by `mfjax.metrics.success`. Yields one dict per (solver, category).
  """
  from mfjax import metrics
  from mfjax.folding import DEFAULT_SEQUENCE, fold_sequence_host
  from mfjax.garments import sample_garments
  for solver in solvers:
    params = sim.SimParams(stretch_solver=solver)
    for category, sides in DEFAULT_SEQUENCE.items():
      gs = sample_garments(seed, category, per_category, resolution=resolution)
      t0 = time.perf_counter()
      _, final, counts, bits = fold_sequence_host(gs, sides, params)
      ok = [bool(metrics.success(category, g.vertices, final[b, :counts[b]]))
            for b, g in enumerate(gs)]
      yield dict(oracle=category, stretch_solver=solver, garments=len(gs),
                 resolution=resolution, success=round(float(np.mean(ok)), 3),
                 per_garment=[int(o) for o in ok],
                 error_bits=sim.describe_errors(int(np.bitwise_or.reduce(bits))),
                 wall_s=round(time.perf_counter() - t0, 1),
                 device=jax.devices()[0].device_kind)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--batch", type=int, nargs="*", default=None)
  ap.add_argument("--steps", type=int, default=None, help="frames per timed rollout")
  ap.add_argument("--vs-mujoco", action="store_true")
  ap.add_argument("--quick", action="store_true")
  ap.add_argument("--garments", action="store_true",
                  help="procedural T-shirts instead of the two-layer grid cloth")
  ap.add_argument("--side", type=int, default=32, help="grid cloth side (2 side^2 - 2 side verts)")
  ap.add_argument("--stretch-solver", default="gauss_seidel", choices=STRETCH_SOLVERS)
  ap.add_argument("--stretch-kernel", default="auto", choices=STRETCH_KERNELS,
                  help="Gauss-Seidel sweeps as XLA passes, one Pallas kernel, or (auto) the "
                       "kernel on a GPU")
  ap.add_argument("--vertex-capacity", type=int, default=None,
                  help="pad every garment to this many vertices (default: the largest's)")
  ap.add_argument("--oracle", type=int, default=0,
                  help="fold N garments per category (default sequences) under each of "
                       "--solvers and print the oracle success; skips the speed runs")
  ap.add_argument("--solvers", default="jacobi,gauss_seidel")
  ap.add_argument("--resolution", type=int, default=600, help="vertices per garment (--oracle)")
  ap.add_argument("--self-collision", choices=("both", "on", "off"), default="both",
                  help="time the rollouts with self-collision on, off, or both (default)")
  ap.add_argument("--profile", metavar="DIR",
                  help="also trace one more rollout per configuration into DIR and add the "
                       "device time per kernel (the 40 largest) to its line")
  args = ap.parse_args(argv)
  if args.oracle:
    for r in oracle_success(args.oracle, args.solvers.split(","), args.resolution):
      print(json.dumps(r), flush=True)
    return
  gpu = jax.devices()[0].platform != "cpu"
  batches = args.batch or ([1024, 4096] if gpu else [16])
  steps = args.steps or (30 if args.quick else 60)
  params = sim.SimParams(stretch_solver=args.stretch_solver, stretch_kernel=args.stretch_kernel)
  ours = {}
  if args.vs_mujoco and args.self_collision != "both":
    ap.error("--vs-mujoco compares both settings; leave --self-collision at both")
  modes = {"both": (False, True), "on": (True,), "off": (False,)}[args.self_collision]
  for b in batches:
    for sc in modes:
      r = bench_ours(b, steps, sc, args.garments, args.side, params, profile=args.profile,
                     vertex_capacity=args.vertex_capacity)
      ours[(b, sc)] = r
      print(json.dumps(r), flush=True)
  if args.vs_mujoco:
    v = next(iter(ours.values()))["vertices"]
    mj = {}
    for sc in (False, True):
      r = bench_mujoco(v, sc, 5.0 if args.quick else 15.0)
      if r is None:
        print(json.dumps({"vs_mujoco": None, "note": "mujoco not installed; skipped"}))
        return
      mj[sc] = r
      print(json.dumps(r), flush=True)
    b = 16 if (16, True) in ours else batches[0]
    # vs_mujoco: how fast each garment of our batch advances relative to MuJoCo's one
    # garment; vs_mujoco_throughput: garment-seconds simulated per wall second (our batch
    # of b garments vs MuJoCo's one), i.e. b x vs_mujoco.
    print(json.dumps({
        "vs_mujoco": round(ours[(b, True)]["sim_s_per_wall_s_per_garment"]
                           / mj[True]["sim_s_per_wall_s_per_garment"], 3),
        "vs_mujoco_throughput": round(b * ours[(b, True)]["sim_s_per_wall_s_per_garment"]
                                      / mj[True]["sim_s_per_wall_s_per_garment"], 3),
        "batch": b, "self_collision": True,
        "ours_sim_s_per_wall_s_per_garment": ours[(b, True)]["sim_s_per_wall_s_per_garment"],
        "mujoco_sim_s_per_wall_s": mj[True]["sim_s_per_wall_s_per_garment"],
        "vs_mujoco_no_selfcollision": round(
            ours[(b, False)]["sim_s_per_wall_s_per_garment"]
            / mj[False]["sim_s_per_wall_s_per_garment"], 3)}), flush=True)


if __name__ == "__main__":
  main()
