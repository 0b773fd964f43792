"""Simulator tests on procedural T-shirts: a sleeve fold that stays on top of the torso
(brute-force NumPy penetration count) and a garment hanging from one shoulder."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import sim

garments = pytest.importorskip("mfjax.garments")

RECORD = 5
FRAMES = 95


def surface_below(points, verts, faces):
  """Max z of the triangles `faces` of `verts` under each point's (x, y); NaN if none."""
  a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
  p = points[:, None, :2]
  v0, v1, v2 = (b - a)[None, :, :2], (c - a)[None, :, :2], p - a[None, :, :2]
  d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
  d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
  den = d00 * d11 - d01 * d01
  den = np.where(np.abs(den) < 1e-14, np.nan, den)
  bv = (d11 * d20 - d01 * d21) / den
  bw = (d00 * d21 - d01 * d20) / den
  bu = 1 - bv - bw
  inside = (bu >= 0) & (bv >= 0) & (bw >= 0)
  z = np.where(inside, bu * a[None, :, 2] + bv * b[None, :, 2] + bw * c[None, :, 2], -np.inf)
  z = z.max(1)
  return np.where(np.isfinite(z), z, np.nan)


@pytest.fixture(scope="module")
def tshirt():
  g = garments.sample_garments(0, "short-sleeve", 1, resolution=800)[0]
  # A coarse mesh (median edge 3.4 cm): collision distance 0.6 x edge (no gaps between
  # the vertex spheres of a triangle), skin to match.
  params = sim.SimParams(collision_distance=0.02, collision_skin=0.01)
  model = sim.build_model(g.vertices, g.faces, params, min_neighbour_capacity=24)
  run = jax.jit(lambda m, s, c: sim.rollout(m, s, c, record_every=RECORD))
  state0 = jax.jit(lambda m: sim.init(m, separate_iterations=30))(model)
  return g, model, run, state0, params


# Gauss-Seidel with its defaults (2 sweeps, compression_compliance 0.2). With
# compression as stiff as tension (0) it hit the speed clamp in this fold on 4 of 4
# perturbations of the start by 1e-6 m; now 0 of 4.
@pytest.mark.parametrize("solver", ["jacobi", "gauss_seidel"])
def test_sleeve_fold_ends_on_top_of_torso(tshirt, solver):
  from experiments.sim_fold_demo import sleeve_fold_controls
  g, model, run, state0, params = tshirt
  if solver != params.stretch_solver:
    model = model.replace(params=model.params.replace(stretch_solver=solver))
  ctrl, fold_x = sleeve_fold_controls(g, fold_frames=60, hold_frames=5, settle_frames=30)
  assert ctrl.gripper_pos.shape[0] == FRAMES
  s, frames = run(model, state0, ctrl)
  assert not sim.check_overflow(s), sim.describe_errors(int(s.error_bits))
  assert not int(s.error_bits) & sim.NONFINITE
  x = np.asarray(s.positions)[: g.num_vertices]
  v0 = g.vertices
  moved = v0[:, 0] < fold_x - 0.01
  # It folded: the moved part now lies mirrored over the torso.
  assert np.mean(x[moved, 0]) > fold_x + 0.03
  front = (g.layer == 1) | (g.layer == 2)
  torso = g.faces[np.all(front[g.faces] & ~moved[g.faces] & (v0[g.faces][:, :, 0] > fold_x + 0.01), 1)]
  z_torso = surface_below(x[moved], x, torso)
  over = ~np.isnan(z_torso)
  assert over.sum() > 0.6 * moved.sum()
  # Contacts are vertex-vertex, so a vertex may sag into a torso triangle's interior; a
  # pass-through would put it a collision distance (2 cm) below. Measured deepest sag:
  # Jacobi 0.2-1.1 mm (varies with float rounding: tiny perturbations of the start),
  # Gauss-Seidel -6 mm (every moved vertex >= 6 mm above the torso surface).
  tol = 2e-3 if solver == "jacobi" else 0.0
  penetrating = over & (x[moved, 2] < z_torso - tol)
  assert int(penetrating.sum()) == 0
  # Released and settled: flat on the table, no vertex below it.
  # (The fold is 4 layers >= a collision distance apart, plus the crease: measured max z
  # 7.1 cm with Gauss-Seidel, whose stiffer crease stands higher; 5.3 cm with Jacobi.)
  assert x[:, 2].min() >= 0.0 and x[:, 2].max() < 5 * float(params.collision_distance)
  # Half a second after release a few vertices still slide off the fold's crease (about
  # 1 cm per recorded frame at the fastest): measured max speed 0.32-0.67 m/s over start
  # perturbations of 1e-6 m and three XLA builds (-O2, -O0, -O0 with the loop emitters),
  # mean 0.007-0.015 m/s. The bounds: settled on the whole, and no vertex near the clamp.
  speed = np.linalg.norm(np.asarray(s.velocities)[: g.num_vertices], axis=1)
  assert speed.mean() < 0.03 and speed.max() < 1.0


# "pallas": the same Gauss-Seidel solver with its sweeps and bending fused into one kernel
# (the GPU benchmark's setting; here in Pallas's interpreter).
@pytest.mark.parametrize("solver,kernel", [("gauss_seidel", "xla"), ("gauss_seidel", "pallas")])
def test_hanging_from_one_shoulder_strain(tshirt, solver, kernel):
  g, _, _, _, params = tshirt
  # Single-layer physics only (the layers' collisions are tested above); more damping so
  # that 1.5 s of simulated time reaches a quasi-static hang.
  model = sim.build_model(g.vertices, g.faces,
                          params.replace(damping=4.0, stretch_solver=solver,
                                         stretch_kernel=kernel))
  run = jax.jit(lambda m, s, c: sim.rollout(m, s, c, record_every=RECORD, self_collision=False))
  x0 = g.vertices[g.keypoints["left_shoulder"]]
  t = np.arange(FRAMES) / 60.0
  u = np.clip(t / 0.8, 0, 1)
  lift = 1.0 * u * u * (3 - 2 * u)
  pos = np.zeros((FRAMES, 2, 3), np.float32)
  pos[:, 0] = x0 + lift[:, None] * np.array([0, 0, 1.0])
  pos[:, 1] = x0
  on = np.zeros((FRAMES, 2), bool)
  on[:, 0] = True
  s, frames = run(model, sim.init(model), sim.Control(jnp.asarray(pos), jnp.asarray(on)))
  x = np.asarray(s.positions)
  assert x[: g.num_vertices, 2].min() > 0.05                  # it hangs clear of the table
  assert x[: g.num_vertices, 2].max() > 0.95                  # lifted by 1 m
  strain = np.asarray(sim.edge_strain(s.positions, model.edges, model.edge_list_mask,
                                      model.rest_positions))[np.asarray(model.edge_list_mask)]
  print(solver, "strain mean %.4f p99 %.4f max %.4f" % (
      strain.mean(), np.percentile(strain, 99), strain.max()))
  # The bound. Gauss-Seidel, 2 sweeps with soft compression (its defaults),
  # measured: p99 0.9 %, max 2.4 % (4 sweeps with stiff compression: max 2.5 %; 2 sweeps
  # with stiff compression: 4.5 %). The Jacobi solver measures mean 0.4 %, p99 4.6 %, max 10.5 % (add "jacobi" above to see):
  # its worst edges are the neckline chain (front and back), whose vertices all sit at
  # their tether limit (r = d) - the geodesics to the far shoulder wrap around the neck
  # hole, so that chain carries the far side's weight sideways, which the radial tethers
  # cannot take, and one averaged Jacobi pass per substep leaves ~c N g h^2 / L of strain.
  # Neither over-relaxation (1.8: 6.6 %), 2 iterations (8.9 %) nor 30 substeps (5.1 %)
  # reach 3 %; still 7.3 % after 5 s of hanging (quasi-static).
  assert strain.max() <= 0.03
