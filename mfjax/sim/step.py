"""The XPBD pipeline: `step` advances one frame (params.substeps substeps), `rollout`
scans steps. Pure functions for one cloth; the caller writes `jit(vmap(rollout))`.

Each substep (h = dt / substeps): predict with gravity and damping-free velocity, place
held vertices on their grippers, then `iterations` times: stretch + bending (Jacobi; or
stretch by `gauss_seidel_sweeps` edge-coloured Gauss-Seidel sweeps, then bending),
self-collision (Jacobi, with layer friction), table (projection + Coulomb friction); the
velocity is the position change over h, then damped. The self-collision neighbour list is
rebuilt every `collision_every` substeps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.sim import collision, grasp, stretch, table, tether
from mfjax.sim.state import (CELL_OVERFLOW, NEIGHBOUR_OVERFLOW, NONFINITE, SKIN_EXCEEDED,
                             ClothState, Control)


def _solve(model, lists, x, x0, w, nbr, nbr_mask, tdist, tanchor, h, self_collision):
  p = model.params
  om = p.relaxation
  edge_nbr, edge_rest, edge_mask, bend_nbr, bend_rest, bend_mask = lists
  lam_e = jnp.zeros_like(edge_rest)
  lam_b = jnp.zeros_like(bend_rest)
  gauss_seidel = p.stretch_solver == "gauss_seidel"
  if gauss_seidel:
    lam_e = jnp.zeros_like(model.colour_rest)
  for _ in range(p.iterations):
    if gauss_seidel:
      for _ in range(p.gauss_seidel_sweeps):
        x, lam_e = stretch.coloured_sweep(x, w, model.colour_nbr, model.colour_rest,
                                          model.colour_mask, p.stretch_compliance / h**2, lam_e)
      dxb, cb, lam_b = stretch.distance_corrections(
          x, w, bend_nbr, bend_rest, bend_mask, p.bend_compliance / h**2, lam_b)
      x = x + om * (dxb / jnp.maximum(cb, 1.0)[None])
    else:
      dxe, ce, lam_e = stretch.distance_corrections(
          x, w, edge_nbr, edge_rest, edge_mask, p.stretch_compliance / h**2, lam_e)
      dxb, cb, lam_b = stretch.distance_corrections(
          x, w, bend_nbr, bend_rest, bend_mask, p.bend_compliance / h**2, lam_b)
      x = x + om * (dxe / jnp.maximum(ce, 1.0)[None] + dxb / jnp.maximum(cb, 1.0)[None])
    if p.tether_iterations:
      x = tether.project_tethers(x, w, tdist, tanchor)
    # Contacts are few per vertex and one side often rests on the table: sum their
    # corrections (no averaging) and alternate with the table projection.
    for _ in range(p.contact_passes if self_collision else 1):
      if self_collision:
        dxc, _ = collision.collision_corrections(x, x0, w, nbr, nbr_mask,
                                                 p.collision_distance, p.self_friction)
        x = x + dxc
      x = table.table_contact(x, x0, w, p.table_height, p.friction_static, p.friction_kinetic)
  return x


def step(model, state: ClothState, control: Control, self_collision: bool = True) -> ClothState:
  """Advances one cloth by one frame of `model.params.dt` seconds.

  Args:
    model: ClothModel (unbatched).
    state: ClothState.
    control: Control with gripper_pos [G, 3] and gripper_on [G].
    self_collision: static; False skips the hash and the repulsion (faster, for tests of
      single layers and benchmarks).
  Returns:
    the new ClothState; `error_bits` gains any overflow / instability bits.
  """
  p = model.params
  n = p.substeps
  every = p.collision_every
  h = p.dt / n
  owner, offset, tdist, tanchor, start_pos = grasp.update_grasp(
      state, control, model.vertex_mask, p.grasp_radius)
  for _ in range(p.tether_iterations):
    for g in range(tdist.shape[0]):
      dg, ag = tether.eikonal_sweep(tdist[g], tanchor[g], model.tri_nbr, model.tri_len,
                                    model.tri_mask)
      tdist, tanchor = tdist.at[g].set(dg), tanchor.at[g].set(ag)
  end_pos = control.gripper_pos.astype(jnp.float32)
  w = jnp.where(owner >= 0, 0.0, model.inv_mass)
  free = (w > 0.0)[None]
  cutoff = p.collision_distance + p.collision_skin
  decay = jnp.exp(-p.damping * h)
  g_h = (h * p.gravity)[:, None]
  offset_t = offset.T
  vmask = model.vertex_mask[None]
  num_real = jnp.maximum(jnp.sum(model.vertex_mask), 1)
  # Incidence lists slot-major ([K, V]) for the solver passes.
  exclude_t = model.exclude_nbr.T
  lists = (model.edge_nbr.T, model.edge_rest.T, model.edge_mask.T, model.bend_nbr.T,
           model.bend_rest.T, model.bend_mask.T)

  # Inside the substeps positions and velocities are structure-of-arrays [3, V].
  def substep(carry, s):
    x, v, bits, nbr, nbr_mask, x_built = carry
    frac = (s + 1).astype(jnp.float32) / n
    gp = start_pos + (end_pos - start_pos) * frac
    v = v + jnp.where(free, g_h, 0.0)
    speed = stretch.safe_norm(v, axis=0)
    too_fast = speed > p.max_speed
    v = jnp.where(too_fast[None], v * (p.max_speed / speed)[None], v)
    xp = grasp.kinematic_positions(x + h * v, owner, offset_t, gp)
    xn = _solve(model, lists, xp, x, w, nbr, nbr_mask, tdist, tanchor, h, self_collision)
    v = (xn - x) * (decay / h)
    bad = jnp.any(too_fast) | ~jnp.all(jnp.isfinite(xn))
    bits = bits | jnp.where(bad, NONFINITE, 0)
    if self_collision:
      # Pair distances change only through relative motion: discount the mean translation.
      disp = (xn - x_built) * vmask
      mean = jnp.sum(disp, axis=1, keepdims=True) / num_real
      moved = jnp.max(jnp.sum((disp - mean) ** 2, axis=0) * model.vertex_mask)
      bits = bits | jnp.where(moved > (0.5 * p.collision_skin) ** 2, SKIN_EXCEEDED, 0)
    return (xn, v, bits, nbr, nbr_mask, x_built), None

  def chunk(carry, c):
    x, v, bits, max_cell, max_nbr = carry
    num = x.shape[1]
    if self_collision:
      nbr, nbr_mask, cov, nov, mc, mn = collision.build_neighbours_slot_major(
          x, model.vertex_mask, exclude_t, cutoff, model.cell_capacity,
          model.neighbour_capacity)
      bits = bits | jnp.where(cov, CELL_OVERFLOW, 0) | jnp.where(nov, NEIGHBOUR_OVERFLOW, 0)
      max_cell = jnp.maximum(max_cell, mc)
      max_nbr = jnp.maximum(max_nbr, mn)
    else:
      nbr = jnp.zeros((1, num), jnp.int32)
      nbr_mask = jnp.zeros((1, num), bool)
    (x, v, bits, *_), _ = jax.lax.scan(
        substep, (x, v, bits, nbr, nbr_mask, x), c * every + jnp.arange(every))
    return (x, v, bits, max_cell, max_nbr), None

  init = (state.positions.T, state.velocities.T, state.error_bits, state.max_cell_occupancy,
          state.max_neighbours)
  (x, v, bits, max_cell, max_nbr), _ = jax.lax.scan(chunk, init, jnp.arange(n // every))
  x, v = x.T, v.T
  return state.replace(
      positions=x, velocities=v, grasp_owner=owner, grasp_offset=offset,
      tether_dist=tdist, tether_anchor=tanchor,
      gripper_pos=end_pos, gripper_on=control.gripper_on.astype(bool), error_bits=bits,
      max_cell_occupancy=max_cell, max_neighbours=max_nbr, time=state.time + p.dt)


def rollout(model, state: ClothState, controls: Control, record_every: int = 1,
            self_collision: bool = True) -> tuple[ClothState, jax.Array]:
  """Runs T = controls.gripper_pos.shape[0] steps by `lax.scan`.

  Args:
    controls: Control with a leading [T] axis.
    record_every: static; record the positions after every k-th step (T % k == 0).
  Returns:
    (final state, frames float32 [T // k, V, 3]); frame i is the state after step
    (i + 1) * k (the initial positions are not included).
  """
  t = controls.gripper_pos.shape[0]
  if t % record_every:
    raise ValueError(f"rollout: {t} steps not divisible by record_every={record_every}")
  chunks = jax.tree.map(lambda a: a.reshape((t // record_every, record_every) + a.shape[1:]),
                        controls)

  def one(s, c):
    return step(model, s, c, self_collision), None

  def rec(s, cs):
    s, _ = jax.lax.scan(one, s, cs)
    return s, s.positions

  return jax.lax.scan(rec, state, chunks)
