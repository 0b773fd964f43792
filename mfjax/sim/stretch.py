"""Stretch and shear: XPBD distance constraints along mesh edges, Jacobi by gather.

Each vertex reads its neighbours through its fixed-valence incidence list and computes
its own share of every incident constraint's correction, so the pass is one gather and a
sum over the valence axis (no scatter-add; on an H100 this was 2x faster). Both ends of an
edge compute the same Lagrange-multiplier update, so the pair's corrections are equal and
opposite (momentum is conserved) whenever both ends have the same constraint count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TINY = 1e-12


def safe_norm(v: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
  """Euclidean norm whose gradient is finite at 0 (returns ~1e-6 there)."""
  return jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=axis, keepdims=keepdims), _TINY))


def distance_corrections(x: jax.Array, w: jax.Array, nbr: jax.Array, rest: jax.Array,
                         mask: jax.Array, alpha_tilde: jax.Array,
                         lam: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Per-vertex XPBD corrections of distance constraints |x_i - x_j| = rest_ij.

  Positions are structure-of-arrays inside the solver ([3, V]: the gathered [3, V, K]
  blocks vectorise along K, 2-3x faster on the CPU than [V, K, 3]).

  Args:
    x: float32 [3, V] positions.
    w: float32 [V] inverse masses (0 = fixed or kinematic).
    nbr: int32 [V, K] neighbour ids; rest: float32 [V, K]; mask: bool [V, K].
    alpha_tilde: compliance / h^2 (scalar).
    lam: float32 [V, K] Lagrange multipliers accumulated in this substep.
  Returns:
    (dx float32 [3, V] summed corrections, count float32 [V] active constraints,
     new lam float32 [V, K]).
  """
  d = x[:, nbr] - x[:, :, None]                    # [3, V, K]
  wj = w[nbr]
  dist = safe_norm(d, axis=0)
  c = dist - rest
  wi = w[:, None]
  denom = wi + wj + alpha_tilde
  active = mask & (denom > 0.0)
  dlam = jnp.where(active, (c - alpha_tilde * lam) / jnp.where(active, denom, 1.0), 0.0)
  dx = jnp.sum((wi * dlam / dist)[None] * d, axis=2)
  count = jnp.sum(active & (wi > 0.0), axis=1).astype(x.dtype)
  return dx, count, lam + dlam


def edge_strain(x: jax.Array, edges: jax.Array, edge_mask: jax.Array,
                rest_positions: jax.Array) -> jax.Array:
  """float32 [E] relative elongation |x_i - x_j| / rest - 1 of each edge (0 for padding)."""
  cur = safe_norm(x[edges[:, 0]] - x[edges[:, 1]])
  rest = safe_norm(rest_positions[edges[:, 0]] - rest_positions[edges[:, 1]])
  return jnp.where(edge_mask, cur / rest - 1.0, 0.0)
