"""Grasping: grippers that grab the free vertices near them and drive them kinematically."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.sim import tether
from mfjax.sim.stretch import take_columns


def update_grasp(state, control, vertex_mask: jax.Array, radius):
  """Applies the rising and falling edges of `control.gripper_on` at the start of a step.

  A falling edge releases the gripper's vertices; a rising edge grabs the free, real
  vertices within `radius` of `control.gripper_pos` (gripper 0 first), recording their
  offsets, and restarts that gripper's tether distances from the grabbed vertices.
  Returns (grasp_owner int32 [V], grasp_offset float32 [V, 3], tether_dist float32 [G, V],
  tether_anchor int32 [G, V], start_pos float32 [G, 3]: where each gripper starts this
  step's linear motion).
  """
  on = control.gripper_on.astype(bool)
  prev_on = state.gripper_on
  rising = on & ~prev_on
  owner = state.grasp_owner
  held_by_off = (owner >= 0) & ~on[jnp.clip(owner, 0)]
  owner = jnp.where(held_by_off, -1, owner)
  offset = jnp.where(held_by_off[:, None], 0.0, state.grasp_offset)
  x = state.positions
  ids = jnp.arange(x.shape[0], dtype=jnp.int32)
  tdist = jnp.where(on[:, None], state.tether_dist, tether.FAR)
  tanchor = state.tether_anchor
  for g in range(on.shape[0]):
    rel = x - control.gripper_pos[g]
    near = jnp.sum(rel * rel, axis=-1) < radius * radius
    grab = rising[g] & (owner < 0) & vertex_mask & near
    owner = jnp.where(grab, g, owner)
    offset = jnp.where(grab[:, None], rel, offset)
    tdist = tdist.at[g].set(jnp.where(rising[g], jnp.where(grab, 0.0, tether.FAR), tdist[g]))
    tanchor = tanchor.at[g].set(jnp.where(rising[g], ids, tanchor[g]))
  start_pos = jnp.where(rising[:, None] | ~prev_on[:, None], control.gripper_pos,
                        state.gripper_pos)
  return owner, offset, tdist, tanchor, start_pos


def kinematic_positions(x: jax.Array, owner: jax.Array, offset: jax.Array,
                        gripper_pos: jax.Array) -> jax.Array:
  """Held vertices placed at gripper_pos[owner] + offset.

  x: float32 [3, V] (structure of arrays); offset: float32 [3, V]; gripper_pos [G, 3].
  """
  held = owner >= 0
  target = take_columns(gripper_pos.T, jnp.clip(owner, 0)) + offset
  return jnp.where(held[None], target, x)


def grasped_vertex_ids(state, gripper: int, capacity: int) -> jax.Array:
  """int32 [capacity] ids of the vertices held by `gripper`, padded with -1 (host or jit)."""
  held = state.grasp_owner == gripper
  idx = jnp.nonzero(held, size=capacity, fill_value=-1)[0]
  return idx.astype(jnp.int32)
