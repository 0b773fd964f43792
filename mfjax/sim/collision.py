"""Self-collision: a sorted cell list with fixed capacities, and vertex-vertex repulsion
with Coulomb friction between touching layers.

The neighbour list (the jax-md pattern) holds, for every vertex, up to `K` other vertices
within `cutoff = collision_distance + collision_skin`; it is rebuilt under jit every
`collision_every` substeps. Cells are cubes of side `cutoff`, so all partners of a vertex
lie in its 27 surrounding cells: 9 rows of 3 cells that are contiguous in the vertices'
sorted cell-key order, each read with at most `cell_capacity` slots. A row or a list that
would need more room sets an overflow flag (never a silent truncation); the host
reallocates and redoes the chunk.

Pairs whose geodesic rest distance is below the collision distance are never pushed apart:
they are the edge-ring neighbours (`exclusion_lists`), kept in shape by the stretch and
bending constraints. Every other pair is at least ~1.7 edge lengths apart along the
surface, more than a collision distance of <= one edge length.
"""

from __future__ import annotations

from typing import Sequence

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

from mfjax.geometry import searchsorted
from mfjax.sim.stretch import safe_norm, take_columns

_COORD_BITS = 10
_COORD_HALF = 1 << (_COORD_BITS - 1)
# The 9 (dy, dz) rows around a cell; each row is the run of cells dx = -1, 0, +1, which
# are consecutive in the sorted order of `_cell_key` (x in the lowest bits).
_ROWS = np.array([(j, k) for j in (-1, 0, 1) for k in (-1, 0, 1)], np.int32)


def exclusion_lists(adjacency: Sequence[Sequence[int]], rings: int = 2) -> list[list[int]]:
  """For each vertex, the other vertices within `rings` edge hops, sorted (host side)."""
  indptr, indices = ring_neighbours(*lists_to_csr(adjacency), rings)
  return [indices[indptr[i]:indptr[i + 1]].tolist() for i in range(len(indptr) - 1)]


def lists_to_csr(lists: Sequence[Sequence[int]]) -> tuple[np.ndarray, np.ndarray]:
  """Python lists of ids -> (indptr int64 [n + 1], indices int64 [sum of lengths])."""
  lengths = np.fromiter((len(r) for r in lists), np.int64, len(lists))
  indptr = np.concatenate([[0], np.cumsum(lengths)])
  indices = np.fromiter((int(x) for r in lists for x in r), np.int64, int(indptr[-1]))
  return indptr, indices


def ring_neighbours(indptr: np.ndarray, indices: np.ndarray,
                    rings: int = 2) -> tuple[np.ndarray, np.ndarray]:
  """Host side: for each vertex of an adjacency in CSR form, the other vertices within
  `rings` hops, as CSR (indptr, indices) with each row sorted (sparse matrix powers)."""
  from scipy import sparse
  n = len(indptr) - 1
  # (int32 path counts: a small integer type could wrap a count to zero)
  adj = sparse.csr_matrix((np.ones(len(indices), np.int32), indices, indptr), shape=(n, n))
  reach, power = adj.astype(bool), adj.astype(bool)
  for _ in range(rings - 1):
    power = (power @ adj).astype(bool)
    reach = reach + power
  reach = sparse.csr_matrix(reach)
  reach.setdiag(False)
  reach.eliminate_zeros()
  reach.sort_indices()
  return reach.indptr.astype(np.int64), reach.indices.astype(np.int64)


def _cell_key(cell, xp):
  """Packs clamped integer cell coordinates [..., 3] into one int32, x in the low bits."""
  c = xp.clip(cell, -_COORD_HALF + 2, _COORD_HALF - 2) + _COORD_HALF
  return c[..., 0] | (c[..., 1] << _COORD_BITS) | (c[..., 2] << (2 * _COORD_BITS))


def measure_occupancy(x: np.ndarray, cutoff: float) -> tuple[int, int]:
  """Host side: (max vertices in a run of 3 cells along x, max neighbours within cutoff)."""
  x = np.asarray(x, np.float64)
  cell = np.floor(x / cutoff).astype(np.int64)
  keys, counts = np.unique(_cell_key(cell, np), return_counts=True)
  lookup = dict(zip(keys.tolist(), counts.tolist()))
  occ_row = 0
  for key in keys.tolist():
    occ_row = max(occ_row, sum(lookup.get(key + dx, 0) for dx in (-1, 0, 1)))
  from scipy.spatial import cKDTree
  pairs = cKDTree(x).query_pairs(cutoff, output_type="ndarray")
  counts = np.bincount(pairs.ravel(), minlength=len(x)) if len(pairs) else np.zeros(1, int)
  return int(occ_row), int(counts.max())


def build_neighbours(x: jax.Array, vertex_mask: jax.Array, exclude_nbr: jax.Array,
                     cutoff: jax.Array, cell_capacity: int, neighbour_capacity: int):
  """Neighbour list of all vertex pairs closer than `cutoff`, by a sorted cell list.

  Cells are cubes of side `cutoff`; vertices are sorted by cell key (x fastest), so the
  three cells dx = -1, 0, 1 of each of the 9 (dy, dz) rows around a vertex are one
  contiguous range of the sorted order, found by binary search.

  Args:
    x: float32 [V, 3]; vertex_mask: bool [V]; exclude_nbr: int32 [V, Kx] (-1 padding).
    cutoff: search radius (scalar), also the cell side.
    cell_capacity: static M, max vertices in one row range (3 cells).
    neighbour_capacity: static K, max neighbours of a vertex.
  Returns:
    nbr int32 [V, K] (self id in empty slots), nbr_mask bool [V, K] (False for empty and
    excluded slots), cell_overflow bool [], nbr_overflow bool [], max_cell int32 [],
    max_nbr int32 [] (the occupancies needed, for reallocation).
  """
  nbr, nbr_mask, *rest = build_neighbours_slot_major(
      x.T, vertex_mask, exclude_nbr.T, cutoff, cell_capacity, neighbour_capacity)
  return (nbr.T, nbr_mask.T, *rest)


def build_neighbours_slot_major(x: jax.Array, vertex_mask: jax.Array, exclude_nbr: jax.Array,
                                cutoff: jax.Array, cell_capacity: int,
                                neighbour_capacity: int):
  """`build_neighbours` on the solver's layouts: x float32 [3, V], exclude_nbr int32
  [Kx, V]; returns nbr int32 [K, V] and nbr_mask bool [K, V] (the same lists, transposed)
  and the same flags.

  The outputs are integers and flags (no gradient flows through them; x enters through
  `stop_gradient`). Under `vmap` on the CPU the garments are processed one after another
  (`lax.map`): XLA:CPU's batched sort, gathers and scatter are ~1.6x slower per garment
  than a loop of unbatched ones. Other backends batch as usual.
  """
  return _build_lists(jax.lax.stop_gradient(x), vertex_mask, exclude_nbr,
                      jax.lax.stop_gradient(cutoff), cell_capacity, neighbour_capacity)


def _batch_all(axis_size: int, in_batched, args) -> tuple:
  """custom_vmap rules: broadcast the unbatched arguments to the batch."""
  return tuple(a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
               for a, b in zip(args, in_batched))


@functools.lru_cache(maxsize=None)
def _build_lists_fn(cell_capacity: int, neighbour_capacity: int):
  """The build for static capacities, with its batching rule (see above)."""
  def one(x, vertex_mask, exclude_nbr, cutoff):
    return _build_lists_impl(x, vertex_mask, exclude_nbr, cutoff, cell_capacity,
                             neighbour_capacity)

  call = custom_vmap(one)

  @call.def_vmap
  def _rule(axis_size, in_batched, *args):
    args = _batch_all(axis_size, in_batched, args)
    if jax.default_backend() == "cpu":
      out = jax.lax.map(lambda a: one(*a), args)
    else:
      out = jax.vmap(one)(*args)
    return out, (True,) * 6

  return call


def maybe_rebuild_neighbours(need: jax.Array, x: jax.Array, vertex_mask: jax.Array,
                             exclude_nbr: jax.Array, cutoff: jax.Array, old_nbr: jax.Array,
                             old_mask: jax.Array, cell_capacity: int, neighbour_capacity: int):
  """`build_neighbours_slot_major` where `need` is True, else the old lists unchanged.

  Args:
    need: bool [] (per garment under vmap).
    x, vertex_mask, exclude_nbr, cutoff, capacities: as `build_neighbours_slot_major`.
    old_nbr, old_mask: int32 / bool [K, V], the lists kept when `need` is False.
  Returns:
    (nbr, nbr_mask, cell_overflow, nbr_overflow, max_cell, max_nbr) as
    `build_neighbours_slot_major`; without a rebuild the flags are False and the counts 0.

  Unbatched this is a real branch (`lax.cond`). Under `vmap` on the CPU the garments are
  processed one after another (`lax.map`), each with its own branch, so a garment that
  has not moved skips its build; on other backends the batch is rebuilt when any garment
  needs it (one branch for the batch), then each garment keeps its old lists or the new.
  """
  return _maybe_build_fn(int(cell_capacity), int(neighbour_capacity))(
      jnp.asarray(need, bool), jax.lax.stop_gradient(x), vertex_mask, exclude_nbr,
      jax.lax.stop_gradient(jnp.asarray(cutoff, jnp.float32)), old_nbr, old_mask)


@functools.lru_cache(maxsize=None)
def _maybe_build_fn(cell_capacity: int, neighbour_capacity: int):
  def build(x, vertex_mask, exclude_nbr, cutoff):
    return _build_lists_impl(x, vertex_mask, exclude_nbr, cutoff, cell_capacity,
                             neighbour_capacity)

  def keep(old_nbr, old_mask):
    zero = jnp.zeros((), jnp.int32)
    return old_nbr, old_mask, jnp.zeros((), bool), jnp.zeros((), bool), zero, zero

  def one(need, x, vertex_mask, exclude_nbr, cutoff, old_nbr, old_mask):
    return jax.lax.cond(need, lambda: build(x, vertex_mask, exclude_nbr, cutoff),
                        lambda: keep(old_nbr, old_mask))

  call = custom_vmap(one)

  @call.def_vmap
  def _rule(axis_size, in_batched, *args):
    args = _batch_all(axis_size, in_batched, args)
    if jax.default_backend() == "cpu":
      return jax.lax.map(lambda a: one(*a), args), (True,) * 6
    need, x, vertex_mask, exclude_nbr, cutoff, old_nbr, old_mask = args

    def rebuild_batch():
      new = jax.vmap(build)(x, vertex_mask, exclude_nbr, cutoff)
      sel = lambda a, b: jnp.where(need.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
      return tuple(sel(a, b) for a, b in zip(new, jax.vmap(keep)(old_nbr, old_mask)))

    out = jax.lax.cond(jnp.any(need), rebuild_batch, lambda: jax.vmap(keep)(old_nbr, old_mask))
    return out, (True,) * 6

  return call


def _build_lists(x, vertex_mask, exclude_nbr, cutoff, cell_capacity, neighbour_capacity):
  return _build_lists_fn(int(cell_capacity), int(neighbour_capacity))(
      x, vertex_mask, exclude_nbr, jnp.asarray(cutoff, jnp.float32))


def _build_lists_impl(x, vertex_mask, exclude_nbr, cutoff, cell_capacity, neighbour_capacity):
  """The cell-list build of `build_neighbours_slot_major` (one garment).

  Every stage works on [slots, V] blocks (vectorised along V): the 9 x M candidates of
  each vertex in row-major (row, slot) order, compacted by a prefix sum.
  """
  v = x.shape[1]
  m, k = cell_capacity, neighbour_capacity
  ids = jnp.arange(v, dtype=jnp.int32)
  cell = jnp.floor(x / cutoff).astype(jnp.int32)                           # [3, V]
  key = jnp.where(vertex_mask, _cell_key(cell.T, jnp), jnp.int32(2 ** 31 - 1))
  order = jnp.argsort(key).astype(jnp.int32)
  skey = key[order]
  rows = cell.T[None, :, :] + jnp.concatenate(
      [jnp.zeros((9, 1), jnp.int32), jnp.asarray(_ROWS)], axis=1)[:, None]  # [9, V, 3]
  lo = _cell_key(rows - jnp.array([1, 0, 0], jnp.int32), jnp)
  hi = _cell_key(rows + jnp.array([1, 0, 0], jnp.int32), jnp)
  start = searchsorted(skey, lo.reshape(-1), side="left").reshape(9, v).astype(jnp.int32)
  stop = searchsorted(skey, hi.reshape(-1), side="right").reshape(9, v).astype(jnp.int32)
  count = jnp.where(vertex_mask[None], stop - start, 0)
  max_cell = jnp.max(count)
  slot = start[:, None, :] + jnp.arange(m, dtype=jnp.int32)[None, :, None]  # [9, M, V]
  valid = jnp.arange(m)[None, :, None] < count[:, None, :]
  cand = order[jnp.clip(slot, 0, v - 1)].reshape(9 * m, v)
  valid = valid.reshape(9 * m, v) & (cand != ids[None])
  d2 = 0.0
  for r in range(3):   # 1-D gathers per coordinate (x[:, cand] is a 4x slower 2-D gather)
    d2 = d2 + (x[r][cand] - x[r][None]) ** 2
  valid &= d2 < cutoff * cutoff

  pos = jnp.cumsum(valid, axis=0, dtype=jnp.int32) - 1                     # [9M, V]
  total = pos[-1] + 1
  max_nbr = jnp.max(total)
  dest = jnp.where(valid & (pos < k), pos, k)
  nbr = jnp.broadcast_to(ids[None], (k + 1, v))
  nbr = nbr.at[dest, ids[None]].set(cand, mode="drop")[:k]
  filled = jnp.arange(k)[:, None] < jnp.minimum(total, k)[None]
  excluded = jnp.zeros((k, v), bool)
  for e in range(exclude_nbr.shape[0]):
    excluded |= nbr == exclude_nbr[e][None]
  return nbr, filled & ~excluded, max_cell > m, max_nbr > k, max_cell, max_nbr


def _slot_correction(x, disp, w, j, mask, distance, friction):
  """One slot of `collision_corrections`: (dx [3, V], count [V]) from partners j [V]."""
  d = x - take_columns(x, j)                       # [3, V]
  dist = safe_norm(d, axis=0)
  pen = distance - dist
  wsum = w + w[j]
  active = mask & (pen > 0.0) & (wsum > 0.0)
  share = jnp.where(active, w / jnp.where(active, wsum, 1.0), 0.0)
  n = d / dist[None]
  rel = disp - take_columns(disp, j)
  rel_t = rel - jnp.sum(rel * n, axis=0, keepdims=True) * n
  t_len = safe_norm(rel_t, axis=0)
  frac = jnp.minimum(1.0, friction * jnp.maximum(pen, 0.0) / t_len)
  dx = (share * pen)[None] * n - (share * frac)[None] * rel_t
  return dx, (active & (w > 0.0)).astype(x.dtype)


def _corrections_all_slots(x, x0, w, nbr, nbr_mask, distance, friction):
  disp = x - x0
  dx = jnp.zeros_like(x)
  count = jnp.zeros_like(w)
  for k in range(nbr.shape[0]):
    ddx, dc = _slot_correction(x, disp, w, nbr[k], nbr_mask[k], distance, friction)
    dx, count = dx + ddx, count + dc
  return dx, count


def _slot_buckets(num_slots: int) -> tuple[int, ...]:
  """Static slot counts the contact pass is compiled for: 0, 1, 2, 4, ... and K."""
  out, b = [0], 1
  while b < num_slots:
    out.append(b)
    b *= 2
  return tuple(out) + (num_slots,)


def slots_in_use(nbr_mask: jax.Array) -> jax.Array:
  """int32 []: one past the last slot any vertex uses (nbr_mask bool [..., K, V])."""
  used = jnp.any(nbr_mask, axis=tuple(i for i in range(nbr_mask.ndim) if i != nbr_mask.ndim - 2))
  return jnp.max(jnp.where(used, jnp.arange(1, used.shape[0] + 1), 0)).astype(jnp.int32)


def _corrections_first_slots(x, x0, w, nbr, nbr_mask, distance, friction, n_used):
  """As `_corrections_all_slots`, over the first `bucket >= n_used` slots only: one
  branch (`lax.switch`) among the `_slot_buckets` counts. Slots from `n_used` on are
  unused, so they would add exactly zero."""
  buckets = _slot_buckets(nbr.shape[-2])

  def first(b):
    def run(args):
      xs, x0s, ws, nb, nm = args
      if b == 0:
        return jnp.zeros_like(xs), jnp.zeros_like(ws)
      return _corrections_all_slots(xs, x0s, ws, nb[..., :b, :], nm[..., :b, :], distance,
                                    friction)
    return run

  # The first bucket >= n_used, counted rather than searched (a search is a loop, and a
  # loop trip costs an accelerator a host sync).
  index = jnp.sum(jnp.asarray(buckets, jnp.int32) < n_used)
  return jax.lax.switch(index, [first(b) for b in buckets], (x, x0, w, nbr, nbr_mask))


def _corrections_used_slots(x, x0, w, nbr, nbr_mask, distance, friction, n_used):
  """As `_corrections_all_slots`, over the first `n_used` slots by a loop with that trip
  count (the slots summed in the same order). One slot body to trace and compile instead
  of the buckets' branches; the CPU's path (on an accelerator a loop with a traced trip
  count costs the host a wait per iteration)."""
  disp = x - x0

  def body(k, acc):
    ddx, dc = _slot_correction(x, disp, w, nbr[k], nbr_mask[k], distance, friction)
    return acc[0] + ddx, acc[1] + dc

  return jax.lax.fori_loop(0, n_used, body, (jnp.zeros_like(x), jnp.zeros_like(w)))


@custom_vmap
def _corrections_skipping(x, x0, w, nbr, nbr_mask, distance, friction):
  n_used = slots_in_use(nbr_mask)
  if jax.default_backend() == "cpu":
    return _corrections_used_slots(x, x0, w, nbr, nbr_mask, distance, friction, n_used)
  return _corrections_first_slots(x, x0, w, nbr, nbr_mask, distance, friction, n_used)


@_corrections_skipping.def_vmap
def _corrections_skipping_rule(axis_size, in_batched, *args):
  args = _batch_all(axis_size, in_batched, args)
  if jax.default_backend() == "cpu":
    # Garment by garment, each looping over the slots it uses.
    out = jax.lax.map(lambda a: _corrections_skipping(*a), args)
  else:
    # One batch, one branch: the slots some garment uses. (A branch costs the host one
    # wait for the device: one per pass, not one per slot.)
    n_used = slots_in_use(args[4])
    out = jax.vmap(_corrections_first_slots, in_axes=(0,) * 7 + (None,))(*args, n_used)
  return out, (True, True)


@jax.custom_jvp
def _corrections_fast(x, x0, w, nbr, nbr_mask, distance, friction):
  return _corrections_skipping(x, x0, w, nbr, nbr_mask, distance, friction)


@_corrections_fast.defjvp
def _corrections_fast_jvp(primals, tangents):
  # The slot skipping is a pure speed-up of the same function: differentiate the plain
  # all-slot version (custom_vmap itself has no reverse-mode rule).
  x, x0, w, nbr, nbr_mask, distance, friction = primals
  tx, tx0, tw, _, _, tdist, tfric = tangents
  return jax.jvp(lambda a, b, c, d, e: _corrections_all_slots(a, b, c, nbr, nbr_mask, d, e),
                 (x, x0, w, distance, friction), (tx, tx0, tw, tdist, tfric))


def collision_corrections(x: jax.Array, x0: jax.Array, w: jax.Array, nbr: jax.Array,
                          nbr_mask: jax.Array, distance: jax.Array,
                          friction: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Jacobi corrections keeping listed pairs >= `distance` apart, with layer friction.

  Args:
    x: float32 [3, V] current positions (structure of arrays); x0: float32 [3, V]
      positions at substep start.
    w: float32 [V] inverse masses.
    nbr, nbr_mask: the neighbour list slot-major, int32 / bool [K, V] (the transpose of
      `build_neighbours`' lists): one 1-D gather per slot, summed slot by slot.
    distance: collision distance; friction: Coulomb coefficient between layers.
  Returns:
    (dx float32 [3, V], count float32 [V] active contacts).

  The lists are compacted (a vertex's partners fill its first slots), and most vertices
  of a garment have a few partners while K is sized for the layers of a fold, so only
  the first slots up to the last one in use are computed. On the CPU: by a loop over
  those slots, garment by garment under `vmap` (one slot body to compile: the shipped
  closed loop on 8 pants compiles in a quarter less time than with the branches below,
  and its folds came out bit for bit the same). Elsewhere: rounded up to a power of two
  (`_slot_buckets`), by one real branch per batch. The result is the all-slot sum (up
  to float rounding where the slots are fused differently); derivatives are those of
  the all-slot sum.
  """
  distance = jnp.asarray(distance, x.dtype)
  friction = jnp.asarray(friction, x.dtype)
  return _corrections_fast(x, x0, w, nbr, nbr_mask, distance, friction)


def separate(model, x: jax.Array, iterations: int = 30) -> jax.Array:
  """Pushes overlapping pairs (e.g. a garment's two layers meshed closer than the
  collision distance) apart by position projection only, so no velocity is created.

  Args:
    model: ClothModel (unbatched). x: float32 [V, 3]. iterations: static.
  Returns:
    float32 [V, 3] positions with listed pairs (nearly) at >= collision_distance and all
    free vertices above the table. The overflow bits are not reported here; the first
    `step` rebuilds the list and reports them.
  """
  p = model.params
  cutoff = p.collision_distance + p.collision_skin
  nbr, nbr_mask, *_ = build_neighbours_slot_major(
      x.T, model.vertex_mask, model.exclude_nbr.T, cutoff, model.cell_capacity,
      model.neighbour_capacity)
  w = model.inv_mass

  def body(_, xs):
    dx, cnt = collision_corrections(xs, xs, w, nbr, nbr_mask, p.collision_distance, 0.0)
    xs = xs + dx / jnp.maximum(cnt, 1.0)[None]
    z = jnp.where(w > 0.0, jnp.maximum(xs[2], p.table_height), xs[2])
    return xs.at[2].set(z)

  return jax.lax.fori_loop(0, iterations, body, x.T).T
