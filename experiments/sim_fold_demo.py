"""Scripted left-sleeve fold of a procedural T-shirt in the XPBD simulator, rendered to GIF.

  python -m experiments.sim_fold_demo [--out /tmp/sim_fold.gif] [--resolution 2000]
                                      [--stretch-solver jacobi|gauss_seidel]

Two grippers take the left cuff and the left sleeve top, carry them along an arc over the
torso (mirror image across a vertical fold line just inside the left armpit), put them
down and release; the garment then settles. Prints a JSON line with the frame count, error
bits, capacities and timing. (tests/test_sim_garment.py runs this fold and counts, by
brute force, the moved vertices below the torso's front panel: 0.)
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mfjax import sim
from mfjax.sim_options import STRETCH_SOLVERS


def sleeve_fold_controls(garment, fold_frames: int = 60, hold_frames: int = 5,
                         settle_frames: int = 30, height: float | None = None,
                         fold_x: float | None = None):
  """Control [T] for folding the garment's left sleeve over the torso.

  Returns (Control with gripper_pos [T, 2, 3], gripper_on [T, 2]; fold_x: the fold line).
  """
  kp = garment.keypoints
  v = np.asarray(garment.vertices, np.float64)
  if fold_x is None:
    fold_x = v[kp["left_armpit"], 0] + 0.02
  starts = np.stack([v[kp["left_cuff"]], v[kp["left_sleeve_top"]]])
  ends = starts.copy()
  ends[:, 0] = 2 * fold_x - starts[:, 0]
  ends[:, 2] = 0.02
  span = np.abs(ends[:, 0] - starts[:, 0]).max()
  height = 0.5 * span if height is None else height
  t = np.linspace(0.0, 1.0, fold_frames)
  s = t * t * (3 - 2 * t)
  path = starts[None] + (ends - starts)[None] * s[:, None, None]
  path[:, :, 2] += height * np.sin(np.pi * s)[:, None]
  total = fold_frames + hold_frames + settle_frames
  pos = np.concatenate([path, np.repeat(path[-1:], hold_frames + settle_frames, 0)])
  on = np.zeros((total, 2), bool)
  on[: fold_frames + hold_frames] = True
  return sim.Control(jnp.asarray(pos, jnp.float32), jnp.asarray(on)), float(fold_x)


def run_fold(garment, params: sim.SimParams | None = None, record_every: int = 5, **kw):
  """Simulates the sleeve fold. Returns (final state, frames [1 + T/k, V, 3], model, fold_x)."""
  model = sim.build_model(garment.vertices, garment.faces, params or sim.SimParams())
  state = jax.jit(lambda m: sim.init(m, separate_iterations=30))(model)
  ctrl, fold_x = sleeve_fold_controls(garment, **kw)
  t = ctrl.gripper_pos.shape[0]
  t -= t % record_every
  ctrl = jax.tree.map(lambda a: a[:t], ctrl)
  state0 = state
  state, frames, model = sim.rollout_with_retry(model, state, ctrl, chunk_steps=record_every * 6,
                                                record_every=record_every)
  frames = jnp.concatenate([state0.positions[None], frames])
  return state, np.asarray(frames), model, fold_x


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--out", default="/tmp/sim_fold.gif")
  ap.add_argument("--resolution", type=int, default=2000)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--stretch-solver", default=None, choices=STRETCH_SOLVERS,
                  help="default: SimParams' default")
  args = ap.parse_args(argv)
  from mfjax.garments import sample_garments
  from mfjax.render import render_mesh_gif
  g = sample_garments(args.seed, "short-sleeve", 1, resolution=args.resolution)[0]
  t0 = time.perf_counter()
  params = sim.SimParams()
  if args.stretch_solver:
    params = params.replace(stretch_solver=args.stretch_solver)
  state, frames, model, fold_x = run_fold(g, params)
  wall = time.perf_counter() - t0
  render_mesh_gif(frames[:, : g.num_vertices], g.faces, args.out, fps=6, layer=g.layer)
  print(json.dumps({"gif": args.out, "garment": g.name, "vertices": g.num_vertices,
                    "frames": int(frames.shape[0]), "wall_s": round(wall, 1),
                    "stretch_solver": params.stretch_solver,
                    "errors": sim.describe_errors(int(state.error_bits)),
                    "cell_capacity": model.cell_capacity,
                    "neighbour_capacity": model.neighbour_capacity}))


if __name__ == "__main__":
  main()
