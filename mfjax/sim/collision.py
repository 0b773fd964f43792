"""Self-collision: a sort-based spatial hash with fixed capacities, and vertex-vertex
repulsion with Coulomb friction between touching layers.

The neighbour list (the jax-md pattern) holds, for every vertex, up to `K` other vertices
within `cutoff = collision_distance + collision_skin`; it is rebuilt under jit every
`collision_every` substeps. Cells are cubes of side `cutoff`, so all partners of a vertex
lie in its 27 surrounding cells; cells are hashed into `hash_size` buckets of at most
`cell_capacity` vertices. A bucket or a list that would need more room sets an overflow
flag (never a silent truncation); the host reallocates and redoes the chunk.

Pairs whose geodesic rest distance is below the collision distance are never pushed apart:
they are the edge-ring neighbours (`exclusion_lists`), kept in shape by the stretch and
bending constraints. Every other pair is at least ~1.7 edge lengths apart along the
surface, more than a collision distance of <= one edge length.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim.stretch import safe_norm

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)],
                    np.int32)
_COORD_BITS = 10
_COORD_HALF = 1 << (_COORD_BITS - 1)
_PRIMES = (73856093, 19349663, 83492791)


def exclusion_lists(adjacency: Sequence[Sequence[int]], rings: int = 2) -> list[list[int]]:
  """For each vertex, the other vertices within `rings` edge hops (host side)."""
  out = []
  for i in range(len(adjacency)):
    seen = {i}
    frontier = [i]
    for _ in range(rings):
      nxt = []
      for a in frontier:
        for b in adjacency[a]:
          if b not in seen:
            seen.add(b)
            nxt.append(b)
      frontier = nxt
    seen.discard(i)
    out.append(sorted(seen))
  return out


def hash_size_for(vertex_capacity: int) -> int:
  """Buckets: the power of two >= 2 x capacity (few hash collisions)."""
  return int(1 << int(np.ceil(np.log2(max(2 * vertex_capacity, 16)))))


def _cell_key(cell, xp):
  """Packs clamped integer cell coordinates [..., 3] into one int32 key."""
  c = xp.clip(cell, -_COORD_HALF + 2, _COORD_HALF - 2) + _COORD_HALF
  return c[..., 0] | (c[..., 1] << _COORD_BITS) | (c[..., 2] << (2 * _COORD_BITS))


def _bucket(cell, hash_size, xp):
  c = xp.clip(cell, -_COORD_HALF + 2, _COORD_HALF - 2).astype(xp.int32)
  h = (c[..., 0] * np.int32(_PRIMES[0])) ^ (c[..., 1] * np.int32(_PRIMES[1])) ^ (
      c[..., 2] * np.int32(_PRIMES[2]))
  return h & np.int32(hash_size - 1)


def measure_occupancy(x: np.ndarray, cutoff: float, hash_size: int,
                      exclude_nbr: np.ndarray | None = None) -> tuple[int, int]:
  """Host-side (max bucket occupancy, max neighbours within cutoff) of positions x [V,3]."""
  with np.errstate(over="ignore"):
    cell = np.floor(np.asarray(x, np.float64) / cutoff).astype(np.int32)
    b = _bucket(cell, hash_size, np)
  occ_cell = int(np.bincount(b, minlength=hash_size).max())
  from scipy.spatial import cKDTree
  pairs = cKDTree(np.asarray(x, np.float64)).query_pairs(cutoff, output_type="ndarray")
  counts = np.bincount(pairs.ravel(), minlength=len(x)) if len(pairs) else np.zeros(1, int)
  return occ_cell, int(counts.max())


def build_neighbours(x: jax.Array, vertex_mask: jax.Array, exclude_nbr: jax.Array,
                     cutoff: jax.Array, cell_capacity: int, neighbour_capacity: int,
                     hash_size: int):
  """Neighbour list of all vertex pairs closer than `cutoff`, by a sorted spatial hash.

  Args:
    x: float32 [V, 3]; vertex_mask: bool [V]; exclude_nbr: int32 [V, Kx] (-1 padding).
    cutoff: search radius (scalar), also the cell side.
    cell_capacity, neighbour_capacity, hash_size: static capacities M, K, H.
  Returns:
    nbr int32 [V, K] (self id in empty slots), nbr_mask bool [V, K] (False for empty and
    excluded slots), cell_overflow bool [], nbr_overflow bool [], max_cell int32 [],
    max_nbr int32 [] (the occupancies needed, for reallocation).
  """
  v = x.shape[0]
  m, k, h = cell_capacity, neighbour_capacity, hash_size
  ids = jnp.arange(v, dtype=jnp.int32)
  cell = jnp.floor(x / cutoff).astype(jnp.int32)
  key = _cell_key(cell, jnp)
  bucket = jnp.where(vertex_mask, _bucket(cell, h, jnp), h)
  order = jnp.argsort(bucket).astype(jnp.int32)
  table = jnp.searchsorted(bucket[order], jnp.arange(h + 1, dtype=jnp.int32)).astype(jnp.int32)

  qcell = cell[:, None, :] + jnp.asarray(_OFFSETS)[None]       # [V, 27, 3]
  qbucket = _bucket(qcell, h, jnp)
  start = table[qbucket]
  count = table[qbucket + 1] - start                           # [V, 27]
  count = jnp.where(vertex_mask[:, None], count, 0)
  max_cell = jnp.max(count)
  slot = start[..., None] + jnp.arange(m, dtype=jnp.int32)     # [V, 27, M]
  valid = jnp.arange(m) < count[..., None]
  cand = order[jnp.clip(slot, 0, v - 1)]
  valid &= key[cand] == _cell_key(qcell, jnp)[..., None]
  valid &= (cand != ids[:, None, None]) & vertex_mask[cand]
  d2 = jnp.sum((x[cand] - x[:, None, None, :]) ** 2, axis=-1)
  valid &= d2 < cutoff * cutoff
  cand = cand.reshape(v, -1)
  valid = valid.reshape(v, -1)

  pos = jnp.cumsum(valid, axis=1, dtype=jnp.int32) - 1
  total = pos[:, -1] + 1
  max_nbr = jnp.max(total)
  dest = jnp.where(valid & (pos < k), pos, k)
  nbr = jnp.broadcast_to(ids[:, None], (v, k + 1))
  nbr = nbr.at[ids[:, None], dest].set(cand, mode="drop")[:, :k]
  filled = jnp.arange(k) < jnp.minimum(total, k)[:, None]
  excluded = jnp.any(nbr[:, :, None] == exclude_nbr[:, None, :], axis=-1)
  nbr_mask = filled & ~excluded
  return nbr, nbr_mask, max_cell > m, max_nbr > k, max_cell, max_nbr


def collision_corrections(x: jax.Array, x0: jax.Array, w: jax.Array, nbr: jax.Array,
                          nbr_mask: jax.Array, distance: jax.Array,
                          friction: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Jacobi corrections keeping listed pairs >= `distance` apart, with layer friction.

  Args:
    x: float32 [V, 3] current positions; x0: float32 [V, 3] positions at substep start.
    w: float32 [V] inverse masses; nbr, nbr_mask: the neighbour list [V, K].
    distance: collision distance; friction: Coulomb coefficient between layers.
  Returns:
    (dx float32 [V, 3], count float32 [V] active contacts).
  """
  xj = x[nbr]
  wj = w[nbr]
  wi = w[:, None]
  d = x[:, None, :] - xj
  dist = safe_norm(d)
  pen = distance - dist
  wsum = wi + wj
  active = nbr_mask & (pen > 0.0) & (wsum > 0.0)
  share = jnp.where(active, wi / jnp.where(active, wsum, 1.0), 0.0)
  n = d / dist[..., None]
  push = (share * pen)[..., None] * n
  rel = (x[:, None, :] - x0[:, None, :]) - (xj - x0[nbr])
  rel_t = rel - jnp.sum(rel * n, axis=-1, keepdims=True) * n
  t_len = safe_norm(rel_t)
  frac = jnp.minimum(1.0, friction * jnp.maximum(pen, 0.0) / t_len)
  fric = -(share * frac)[..., None] * rel_t
  dx = jnp.sum(push + fric, axis=1)
  count = jnp.sum(active & (wi > 0.0), axis=1).astype(x.dtype)
  return dx, count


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
  nbr, nbr_mask, *_ = build_neighbours(x, model.vertex_mask, model.exclude_nbr, cutoff,
                                       model.cell_capacity, model.neighbour_capacity,
                                       model.hash_size)
  w = model.inv_mass

  def body(_, x):
    dx, cnt = collision_corrections(x, x, w, nbr, nbr_mask, p.collision_distance, 0.0)
    x = x + dx / jnp.maximum(cnt, 1.0)[:, None]
    z = jnp.where(w > 0.0, jnp.maximum(x[:, 2], p.table_height), x[:, 2])
    return x.at[:, 2].set(z)

  return jax.lax.fori_loop(0, iterations, body, x)
