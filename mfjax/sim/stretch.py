"""Stretch and shear: XPBD distance constraints along mesh edges, Jacobi by gather.

Each vertex reads its neighbours through its fixed-valence incidence list and computes
its own share of every incident constraint's correction, so the pass is one gather and a
sum over the valence axis (no scatter-add; on an H100 this was 2x faster). Both ends of an
edge compute the same Lagrange-multiplier update, so the pair's corrections are equal and
opposite (momentum is conserved) whenever both ends have the same constraint count.

`SimParams.stretch_solver="gauss_seidel"` instead sweeps the edges colour by colour
(`coloured_sweep`, a host-computed proper edge colouring with at most valence + 1
colours): still one gather per colour and no scatter, but each correction is applied in
full and seen by the next colour, which converges several times faster along the long
chains of edges that carry a hanging garment's weight.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_TINY = 1e-12


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
  """Euclidean norm whose gradient is finite at 0 (returns ~1e-6 there)."""
  return jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=axis, keepdims=keepdims), _TINY))


def take_columns(a: jax.Array, j: jax.Array) -> jax.Array:
  """a[:, j] for a [R, V] (structure of arrays) and ids j int32 [V], as one 1-D gather
  from the flattened array.

  Under `vmap`, XLA puts a 2-D gather a[:, j] in its canonical form: it gathers [V, R]
  rows and transposes them back to [R, V], one transpose per gather. With batch 1024
  those transposes were the simulator's largest kernel on an H100 (15 % of its time);
  gathering R * V scalars at j + r * V writes [R, V] directly.
  """
  r, v = a.shape
  offsets = (jnp.arange(r, dtype=j.dtype) * v)[:, None]
  return a.reshape(r * v)[j[None] + offsets]


def distance_corrections(x: jax.Array, w: jax.Array, nbr: jax.Array, rest: jax.Array,
                         mask: jax.Array, alpha_tilde: jax.Array,
                         lam: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Per-vertex XPBD corrections of distance constraints |x_i - x_j| = rest_ij.

  Positions are structure-of-arrays inside the solver ([3, V]) and the incidence lists
  slot-major ([K, V]): each slot is one 1-D gather and elementwise work along V, summed
  slot by slot (on the CPU 3x faster than one [3, V, K] block, which XLA does not
  vectorise along a short K axis).

  Args:
    x: float32 [3, V] positions.
    w: float32 [V] inverse masses (0 = fixed or kinematic).
    nbr: int32 [K, V] neighbour ids (slot-major, e.g. `model.edge_nbr.T`);
    rest: float32 [K, V]; mask: bool [K, V].
    alpha_tilde: compliance / h^2 (scalar).
    lam: float32 [K, V] Lagrange multipliers accumulated in this substep.
  Returns:
    (dx float32 [3, V] summed corrections, count float32 [V] active constraints,
     new lam float32 [K, V]).
  """
  dx = jnp.zeros_like(x)
  count = jnp.zeros_like(w)
  lams = []
  free = w > 0.0
  for k in range(nbr.shape[0]):
    j = nbr[k]
    d = take_columns(x, j) - x                     # [3, V]
    dist = safe_norm(d, axis=0)
    c = dist - rest[k]
    denom = w + w[j] + alpha_tilde
    active = mask[k] & (denom > 0.0)
    dlam = jnp.where(active, (c - alpha_tilde * lam[k]) / jnp.where(active, denom, 1.0), 0.0)
    dx = dx + (w * dlam / dist)[None] * d
    count = count + (active & free).astype(x.dtype)
    lams.append(lam[k] + dlam)
  return dx, count, jnp.stack(lams)


def edge_strain(x: jax.Array, edges: jax.Array, edge_mask: jax.Array,
                rest_positions: jax.Array) -> jax.Array:
  """float32 [E] relative elongation |x_i - x_j| / rest - 1 of each edge (0 for padding)."""
  cur = safe_norm(x[edges[:, 0]] - x[edges[:, 1]])
  rest = safe_norm(rest_positions[edges[:, 0]] - rest_positions[edges[:, 1]])
  return jnp.where(edge_mask, cur / rest - 1.0, 0.0)


def edge_colouring(edges: np.ndarray, num_vertices: int, num_colours: int) -> np.ndarray:
  """Host side: a proper edge colouring (no two edges sharing a vertex share a colour).

  Greedy first (most constrained edges first); an edge that finds no colour free at both
  ends is coloured by one Misra-Gries step (fan rotation and a cd-path flip), which
  always succeeds with `num_colours` >= max degree + 1 (Vizing's bound).

  Args:
    edges: int [E, 2] undirected edges, no duplicates or loops.
    num_vertices: V (ids in [0, V)).
    num_colours: C >= max degree + 1.
  Returns:
    int32 [E] colours in [0, C).
  Raises:
    ValueError if C < max degree + 1.
  """
  edges = np.asarray(edges, np.int64).reshape(-1, 2)
  deg = np.bincount(edges.ravel(), minlength=num_vertices) if len(edges) else np.zeros(1, int)
  if num_colours < int(deg.max()) + 1:
    raise ValueError(f"edge_colouring: {num_colours} colours < max degree {int(deg.max())} + 1")
  at = []                                          # at[v][colour] = neighbour (if needed)
  used = [0] * num_vertices                        # bit c set: colour c is at v
  colour = {}

  def lowest_free(bits):
    """The smallest colour whose bit is clear, or None."""
    c = (~bits & (bits + 1)).bit_length() - 1
    return c if c < num_colours else None

  def free(v):
    return lowest_free(used[v])

  def is_free(v, c):
    return c not in at[v]

  def set_colour(a, b, c):
    old = colour.pop((min(a, b), max(a, b)), None)
    if old is not None:
      del at[a][old], at[b][old]
      used[a] &= ~(1 << old)
      used[b] &= ~(1 << old)
    if c is not None:
      colour[(min(a, b), max(a, b))] = c
      at[a][c], at[b][c] = b, a
      used[a] |= 1 << c
      used[b] |= 1 << c

  def misra_gries(u, v):
    neighbours = [int(w) for w in adj[u]]
    fan = [v]
    while True:
      last = fan[-1]
      nxt = next((w for w in neighbours if w not in fan and (min(u, w), max(u, w)) in colour
                  and is_free(last, colour[(min(u, w), max(u, w))])), None)
      if nxt is None:
        break
      fan.append(nxt)
    c, d = free(u), free(fan[-1])
    # Flip the cd-path from u (it starts with a d edge, since c is free on u).
    path, a, want = [], u, d
    while want in at[a]:
      b = at[a][want]
      path.append((a, b, want))
      a, want = b, (c if want == d else d)
    for a, b, _ in path:
      set_colour(a, b, None)
    for a, b, col in path:
      set_colour(a, b, c if col == d else d)
    # The first fan vertex with d free whose prefix is still a fan.
    for j, w in enumerate(fan):
      prefix_ok = all(
          (min(u, fan[i + 1]), max(u, fan[i + 1])) in colour
          and is_free(fan[i], colour[(min(u, fan[i + 1]), max(u, fan[i + 1]))])
          for i in range(j))
      if prefix_ok and is_free(w, d):
        break
    else:  # pragma: no cover - guaranteed by the Misra-Gries argument
      raise AssertionError("edge_colouring: no fan vertex with the free colour")
    shifted = [colour[(min(u, fan[i + 1]), max(u, fan[i + 1]))] for i in range(j)]
    for i in range(j + 1):
      if (min(u, fan[i]), max(u, fan[i])) in colour:
        set_colour(u, fan[i], None)
    for i in range(j):
      set_colour(u, fan[i], shifted[i])
    set_colour(u, fan[j], d)

  order = np.argsort(-(deg[edges[:, 0]] + deg[edges[:, 1]]), kind="stable").tolist()
  pairs = edges.tolist()
  # Greedy on bitmasks alone while every edge finds a free colour (the common case);
  # the dictionaries Misra-Gries needs are built only when an edge does not.
  result = [-1] * len(pairs)
  start = len(order)
  for n, e in enumerate(order):
    a, b = pairs[e]
    c = lowest_free(used[a] | used[b])
    if c is None:
      start = n
      break
    result[e] = c
    used[a] |= 1 << c
    used[b] |= 1 << c
  if start < len(order):
    at.extend(dict() for _ in range(num_vertices))
    adj = [[] for _ in range(num_vertices)]
    for a, b in pairs:
      adj[a].append(b)
      adj[b].append(a)
    for e in order[:start]:
      a, b = pairs[e]
      colour[(min(a, b), max(a, b))] = result[e]
      at[a][result[e]], at[b][result[e]] = b, a
    for e in order[start:]:
      a, b = pairs[e]
      c = lowest_free(used[a] | used[b])
      if c is None:
        misra_gries(a, b)
      else:
        set_colour(a, b, c)
    result = [colour[(min(a, b), max(a, b))] for a, b in pairs]
  return np.array(result, np.int32)


def coloured_sweep(x: jax.Array, w: jax.Array, nbr: jax.Array, rest: jax.Array,
                   mask: jax.Array, alpha_tilde: jax.Array, lam: jax.Array,
                   compression_tilde: jax.Array = 0.0) -> tuple[jax.Array, jax.Array]:
  """One Gauss-Seidel sweep of the edge constraints, colour by colour.

  Within a colour every vertex has at most one edge, so both ends of each edge apply
  their full XPBD correction at once (no averaging, no conflicts) and the next colour
  sees the result. Both ends compute bit-identical multiplier updates (the same sums in
  mirrored order), so each pair's corrections are equal and opposite up to the mass ratio.

  Args:
    x: float32 [3, V] positions; w: float32 [V] inverse masses.
    nbr: int32 [C, V] the partner of each vertex in colour c (itself: none);
    rest: float32 [C, V] rest lengths; mask: bool [C, V].
    alpha_tilde: compliance / h^2; lam: float32 [C, V] multipliers of this substep.
    compression_tilde: compression compliance / h^2 (> 0) for edges shorter than rest:
      such an edge is corrected by C / (w_i + w_j + alpha_tilde + compression_tilde)
      (PBD-style, without the multiplier: an edge that flips between stretched and
      compressed within a substep would otherwise carry the stiff tension multiplier into
      the soft branch and pop). 0 treats compression like tension (XPBD).
  Returns:
    (x float32 [3, V], lam float32 [C, V]).
  """
  # The colours run as an unrolled Python loop (C is static and small): a `lax.scan` over
  # them is a device loop whose per-trip overhead dominates these small passes (on the
  # CPU the unrolled sweep was 1.2x faster; the numbers are the same).
  lams = []
  for k in range(nbr.shape[0]):
    j = nbr[k]
    d = take_columns(x, j) - x
    dist = safe_norm(d, axis=0)
    c = dist - rest[k]
    soft = (c < 0.0) & (compression_tilde > 0.0)
    denom = w + w[j] + alpha_tilde + jnp.where(soft, compression_tilde, 0.0)
    active = mask[k] & (denom > 0.0)
    num = c - jnp.where(soft, 0.0, alpha_tilde * lam[k])
    dlam = jnp.where(active, num / jnp.where(active, denom, 1.0), 0.0)
    x = x + (w * dlam / dist)[None] * d
    lams.append(lam[k] + dlam)
  return x, jnp.stack(lams)
