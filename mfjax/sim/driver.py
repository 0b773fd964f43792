"""Host-side driver: run a rollout in chunks and, when a collision buffer overflows,
reallocate larger capacities and redo the chunk (the jax-md neighbour-list pattern)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim.model import grown_collision_capacities
from mfjax.sim.state import OVERFLOW_BITS, init
from mfjax.sim.step import rollout


@functools.lru_cache(maxsize=None)
def _jitted(batched: bool, record_every: int, self_collision: bool):
  f = lambda m, s, c: rollout(m, s, c, record_every, self_collision)
  if batched:
    f = jax.vmap(f, in_axes=(0, 0, 1))
  return jax.jit(f)


@functools.lru_cache(maxsize=None)
def _init_batch_fn(separate_iterations: int):
  return jax.jit(jax.vmap(lambda m, x: init(m, x, separate_iterations=separate_iterations)))


def init_batch(model, positions=None, *, separate_iterations: int = 0):
  """`init` of a batch (leading axis B on model and positions), one compiled function per
  `separate_iterations` for the whole process, so callers that fold batch after batch do
  not rebuild and recompile it.

  Args:
    model: batched ClothModel (`build_batch`).
    positions: float [B, n, 3] or None (each garment's rest shape, as `init` takes it).
    separate_iterations: as in `init` (static).
  Returns:
    batched ClothState.
  """
  x = model.rest_positions if positions is None else positions
  return _init_batch_fn(int(separate_iterations))(model, x)


def rollout_with_retry(model, state, controls, *, chunk_steps: int = 20, record_every: int = 1,
                       self_collision: bool = True, batched: bool = False,
                       max_retries: int = 4, growth: float = 1.5):
  """Runs `rollout` chunk by chunk; on an overflow bit, grows capacities and redoes it.

  Args:
    model, state: one cloth, or a batch (leading axis B) when `batched`.
    controls: Control with a leading [T] axis (batched: [T, B, ...]).
    chunk_steps: steps per chunk (a multiple of record_every).
  Returns:
    (final state, frames [T // record_every, V, 3] (batched: [B, T//k, V, 3]), the model
    with the capacities finally used).
  Raises:
    RuntimeError if the overflow persists after max_retries reallocations.
  """
  t = controls.gripper_pos.shape[0]
  if chunk_steps % record_every:
    raise ValueError(f"chunk_steps {chunk_steps} must be a multiple of record_every {record_every}")
  frames = []
  start = 0
  while start < t:
    stop = min(t, start + chunk_steps)
    ctrl = jax.tree.map(lambda a: a[start:stop], controls)
    for attempt in range(max_retries + 1):
      new_state, fr = _jitted(batched, record_every, self_collision)(model, state, ctrl)
      before = np.asarray(state.error_bits) & OVERFLOW_BITS
      now = np.asarray(new_state.error_bits) & OVERFLOW_BITS
      if not np.any(now & ~before):
        break
      if attempt == max_retries:
        raise RuntimeError(f"rollout_with_retry: collision buffers still overflow after "
                           f"{max_retries} reallocations (cell {model.cell_capacity}, "
                           f"neighbours {model.neighbour_capacity})")
      model = grown_collision_capacities(model, new_state, growth)
    state = new_state
    frames.append(fr)
    start = stop
  return state, jnp.concatenate(frames, axis=1 if batched else 0), model
