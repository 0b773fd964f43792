"""The table: the plane z = table_height, no vertex below it, Coulomb friction.

Position-based friction (Macklin et al. 2014): the tangential displacement of a touching
vertex over the substep is cancelled while it is below mu_s times the penetration depth
(static), else shortened by mu_k times the depth (kinetic). A vertex resting under gravity
penetrates g h^2 per substep, so the kinetic branch decelerates it by mu_k g: Coulomb.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.sim.stretch import _TINY


def table_contact(x: jax.Array, x0: jax.Array, w: jax.Array, height, mu_static,
                  mu_kinetic) -> jax.Array:
  """Projects free vertices above the table and applies friction.

  Args:
    x: float32 [3, V] positions (structure of arrays) after the other constraints;
      x0: float32 [3, V] positions at the start of the substep; w: float32 [V] inverse
      masses (0: not moved).
  Returns:
    float32 [3, V] corrected positions.
  """
  pen = height - x[2]
  touching = (pen > 0.0) & (w > 0.0)
  d = x - x0
  t = jnp.sqrt(jnp.maximum(d[0] * d[0] + d[1] * d[1], _TINY))
  static = t < mu_static * pen
  keep = jnp.where(static, 0.0, 1.0 - jnp.minimum(1.0, mu_kinetic * pen / t))
  # Rows selected by `where` rather than sliced and concatenated: XLA's CPU fusion of a
  # concatenate re-evaluates the producer of x (the contact solve) per row, 3x slower.
  row = jnp.arange(3)[:, None]
  contact = jnp.where(row == 2, height, x0 + keep[None] * d)
  return jnp.where(touching[None], contact, x)
