"""The XPBD pipeline: `step` advances one frame (params.substeps substeps), `rollout`
scans steps. Pure functions for one cloth; the caller writes `jit(vmap(rollout))`.

Each substep (h = dt / substeps): predict with gravity and damping-free velocity, place
held vertices on their grippers, then `iterations` times: stretch + bending (Jacobi; or
stretch by `gauss_seidel_sweeps` edge-coloured Gauss-Seidel sweeps, then bending),
self-collision (Jacobi, with layer friction), table (projection + Coulomb friction); the
velocity is the position change over h, then damped. The self-collision neighbour list is
checked every `collision_every` substeps and rebuilt only when the vertices moved enough to
need it (the list is kept in the state between steps).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.sim import collision, grasp, stretch, stretch_kernel, table, tether
from mfjax.sim.state import (CELL_OVERFLOW, NEIGHBOUR_OVERFLOW, NONFINITE, SKIN_EXCEEDED,
                             ClothState, Control, empty_neighbours)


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
      # The sweeps and the relaxed bending pass: one fused kernel, or the XLA passes.
      passes = (stretch_kernel.coloured_sweeps if stretch_kernel.uses_kernel(p.stretch_kernel)
                else stretch_kernel.reference_sweeps)
      x, lam_e, lam_b = passes(
          x, w, model.colour_nbr, model.colour_rest, p.stretch_compliance / h**2, lam_e,
          p.compression_compliance / h**2, sweeps=p.gauss_seidel_sweeps,
          bending=stretch_kernel.Bending(bend_nbr, bend_rest, bend_mask,
                                         p.bend_compliance / h**2, om, lam_b))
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


def conform_neighbours(model, state: ClothState) -> ClothState:
  """The state with a fresh (invalid) neighbour list if its list does not have the model's
  neighbour capacity (after a reallocation on overflow); else the state itself."""
  if state.collision_nbr.shape[-2] == model.neighbour_capacity:
    return state
  return state.replace(**empty_neighbours(model, state.positions))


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

  skin_half = 0.5 * p.collision_skin
  chunk_time = every * h

  def relative(d):
    """Per-vertex squared norm of d [3, V] minus its mean over the real vertices."""
    d = d * vmask
    mean = jnp.sum(d, axis=1, keepdims=True) / num_real
    return jnp.sum((d - mean) ** 2, axis=0) * model.vertex_mask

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
      moved = jnp.max(relative(xn - x_built))
      bits = bits | jnp.where(moved > skin_half ** 2, SKIN_EXCEEDED, 0)
    return (xn, v, bits, nbr, nbr_mask, x_built), None

  def chunk(carry, c):
    x, v, bits, max_cell, max_nbr, nbr, nbr_mask, x_built, valid, builds = carry
    if self_collision:
      # Rebuild the list only when a vertex could otherwise move more than skin / 2
      # (relative to the mean) before the next chance to rebuild: its displacement since
      # the last build plus 1.5 x the fastest relative speed over one chunk. The list
      # holds every pair within collision_distance + skin, so a kept list gives the same
      # contacts as a fresh one; a miss is still reported by the skin bit above.
      ahead = 1.5 * chunk_time * jnp.sqrt(jnp.max(relative(v)))
      need = ~valid | (jnp.sqrt(jnp.max(relative(x - x_built))) + ahead > skin_half)
      nbr, nbr_mask, cov, nov, mc, mn = collision.maybe_rebuild_neighbours(
          need, x, model.vertex_mask, exclude_t, cutoff, nbr, nbr_mask, model.cell_capacity,
          model.neighbour_capacity)
      x_built = jnp.where(need, x, x_built)
      valid = jnp.ones((), bool)
      builds = builds + need.astype(jnp.int32)
      bits = bits | jnp.where(cov, CELL_OVERFLOW, 0) | jnp.where(nov, NEIGHBOUR_OVERFLOW, 0)
      max_cell = jnp.maximum(max_cell, mc)
      max_nbr = jnp.maximum(max_nbr, mn)
    (x, v, bits, *_), _ = jax.lax.scan(
        substep, (x, v, bits, nbr, nbr_mask, x_built), c * every + jnp.arange(every))
    return (x, v, bits, max_cell, max_nbr, nbr, nbr_mask, x_built, valid, builds), None

  state = conform_neighbours(model, state)
  nbr, nbr_mask, x_built, valid = (state.collision_nbr, state.collision_mask,
                                   state.collision_ref.T, state.collision_valid)
  init = (state.positions.T, state.velocities.T, state.error_bits, state.max_cell_occupancy,
          state.max_neighbours, nbr, nbr_mask, x_built, valid, state.neighbour_builds)
  (x, v, bits, max_cell, max_nbr, nbr, nbr_mask, x_built, valid, builds), _ = jax.lax.scan(
      chunk, init, jnp.arange(n // every))
  x, v = x.T, v.T
  return state.replace(
      positions=x, velocities=v, grasp_owner=owner, grasp_offset=offset,
      tether_dist=tdist, tether_anchor=tanchor,
      gripper_pos=end_pos, gripper_on=control.gripper_on.astype(bool), error_bits=bits,
      max_cell_occupancy=max_cell, max_neighbours=max_nbr, time=state.time + p.dt,
      collision_nbr=nbr, collision_mask=nbr_mask, collision_ref=x_built.T,
      collision_valid=valid, neighbour_builds=builds)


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

  state = conform_neighbours(model, state)

  def one(s, c):
    return step(model, s, c, self_collision), None

  def rec(s, cs):
    s, _ = jax.lax.scan(one, s, cs)
    return s, s.positions

  return jax.lax.scan(rec, state, chunks)
