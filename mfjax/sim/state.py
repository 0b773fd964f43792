"""`ClothState` (what changes during a rollout), `Control`, `init`, and the error bits."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NUM_GRIPPERS = 2

# Bits of `ClothState.error_bits` (OR-ed over the rollout; the host checks them).
CELL_OVERFLOW = 1 << 0       # a spatial-hash bucket held more than cell_capacity vertices
NONFINITE = 1 << 1           # NaN/inf positions, or a speed above max_speed (instability)
NEIGHBOUR_OVERFLOW = 1 << 2  # a vertex had more than neighbour_capacity collision candidates
SKIN_EXCEEDED = 1 << 3       # a vertex moved more than skin/2 between neighbour rebuilds
OVERFLOW_BITS = CELL_OVERFLOW | NEIGHBOUR_OVERFLOW
ERROR_NAMES = {CELL_OVERFLOW: "cell_overflow", NONFINITE: "nonfinite_or_unstable",
               NEIGHBOUR_OVERFLOW: "neighbour_overflow", SKIN_EXCEEDED: "skin_exceeded"}


@struct.dataclass
class Control:
  """Per-step gripper command (add a leading [T] axis for `rollout`).

  Attributes:
    gripper_pos: float32 [G, 3], the gripper position at the end of the step (m); during
      the step it moves linearly from the previous command.
    gripper_on: bool [G]. On a rising edge the gripper grabs the free vertices within
      `params.grasp_radius` of `gripper_pos` and drives them kinematically keeping their
      offsets; on a falling edge it releases them to the dynamics.
  """

  gripper_pos: jax.Array
  gripper_on: jax.Array


@struct.dataclass
class ClothState:
  """Dynamic state of one cloth.

  Attributes:
    positions: float32 [V, 3] (m).
    velocities: float32 [V, 3] (m/s).
    grasp_owner: int32 [V], the gripper holding each vertex, -1 when free.
    grasp_offset: float32 [V, 3], vertex position minus gripper position when grabbed.
    tether_dist: float32 [G, V], geodesic rest distance (an upper bound) of each vertex
      to its anchor, the nearest vertex held by gripper g (1e9: not reached / not held).
    tether_anchor: int32 [G, V], that anchor vertex.
    gripper_pos: float32 [G, 3], the last commanded gripper positions.
    gripper_on: bool [G], the last commanded gripper states.
    error_bits: int32 [], OR of the bits above since `init`.
    max_cell_occupancy: int32 [], largest hash-bucket occupancy seen (collision buffer use).
    max_neighbours: int32 [], largest candidate count of a vertex seen.
    time: float32 [] simulated seconds.
    collision_nbr: int32 [K, V], the self-collision neighbour list (slot-major; K =
      model.neighbour_capacity), kept between steps and rebuilt only when the vertices
      have moved enough to need it (see `sim.step`).
    collision_mask: bool [K, V], its valid slots.
    collision_ref: float32 [V, 3], the positions it was built at.
    collision_valid: bool [], False until the first build.
    neighbour_builds: int32 [], neighbour-list builds since `init` (a diagnostic: at most
      substeps / collision_every per step).
  """

  positions: jax.Array
  velocities: jax.Array
  grasp_owner: jax.Array
  grasp_offset: jax.Array
  tether_dist: jax.Array
  tether_anchor: jax.Array
  gripper_pos: jax.Array
  gripper_on: jax.Array
  error_bits: jax.Array
  max_cell_occupancy: jax.Array
  max_neighbours: jax.Array
  time: jax.Array
  collision_nbr: jax.Array
  collision_mask: jax.Array
  collision_ref: jax.Array
  collision_valid: jax.Array
  neighbour_builds: jax.Array


def init(model, positions=None, velocities=None, num_grippers: int = NUM_GRIPPERS,
         separate_iterations: int = 0) -> ClothState:
  """Initial state of an unbatched model: at rest at `positions` (default: rest shape).

  Args:
    model: ClothModel (unbatched; vmap `init` for a batch).
    positions: float [n, 3] with n <= vertex capacity; rows past n keep the rest (padding)
      positions.
    velocities: float [n, 3] or None (zero).
    separate_iterations: static; > 0 first pushes apart vertex pairs closer than the
      collision distance (e.g. garment layers meshed a few mm apart) by that many
      position-only projections (`collision.separate`), so the first steps do not pop.
  """
  cap = model.rest_positions.shape[-2]
  x = model.rest_positions
  if positions is not None:
    positions = jnp.asarray(positions, jnp.float32)
    if positions.ndim != 2 or positions.shape[-1] != 3 or positions.shape[0] > cap:
      raise ValueError(f"init: positions must be [n <= {cap}, 3], got {positions.shape}")
    x = x.at[:positions.shape[0]].set(positions)
  if separate_iterations:
    from mfjax.sim.collision import separate
    x = separate(model, x, separate_iterations)
  v = jnp.zeros_like(x)
  if velocities is not None:
    velocities = jnp.asarray(velocities, jnp.float32)
    if velocities.ndim != 2 or velocities.shape[-1] != 3 or velocities.shape[0] > cap:
      raise ValueError(f"init: velocities must be [n <= {cap}, 3], got {velocities.shape}")
    v = v.at[:velocities.shape[0]].set(velocities)
  return ClothState(
      positions=x, velocities=v,
      grasp_owner=jnp.full((cap,), -1, jnp.int32), grasp_offset=jnp.zeros_like(x),
      tether_dist=jnp.full((num_grippers, cap), 1e9, jnp.float32),
      tether_anchor=jnp.tile(jnp.arange(cap, dtype=jnp.int32), (num_grippers, 1)),
      gripper_pos=jnp.zeros((num_grippers, 3), jnp.float32),
      gripper_on=jnp.zeros((num_grippers,), bool),
      error_bits=jnp.zeros((), jnp.int32), max_cell_occupancy=jnp.zeros((), jnp.int32),
      max_neighbours=jnp.zeros((), jnp.int32), time=jnp.zeros((), jnp.float32),
      neighbour_builds=jnp.zeros((), jnp.int32), **empty_neighbours(model, x))


def empty_neighbours(model, positions) -> dict:
  """The state's neighbour-list fields before a first build (the list is marked invalid,
  so the next `step` with self-collision builds it)."""
  cap = positions.shape[-2]
  k = int(model.neighbour_capacity)
  return dict(collision_nbr=jnp.broadcast_to(jnp.arange(cap, dtype=jnp.int32), (k, cap)),
              collision_mask=jnp.zeros((k, cap), bool),
              collision_ref=jnp.asarray(positions, jnp.float32),
              collision_valid=jnp.zeros((), bool))


def check_overflow(state: ClothState) -> np.ndarray:
  """Host side: bool (per garment for a batch) - did a collision buffer overflow?"""
  return (np.asarray(state.error_bits) & OVERFLOW_BITS) != 0


def describe_errors(bits) -> list[str]:
  """Names of the error bits set in an int (host side)."""
  bits = int(bits)
  return [name for bit, name in ERROR_NAMES.items() if bits & bit]
