"""The Gauss-Seidel stretch sweeps of one substep as one GPU kernel (Pallas, Triton).

`stretch.coloured_sweep` runs each colour as its own XLA pass: with two sweeps of about
nine colours that is ~18 kernels a substep, each reading the batch's positions, partner
tables and multipliers from memory. Here one program per garment keeps its vertices'
positions and multipliers in registers for all sweeps and colours, exchanges positions
through a [3, V] buffer that stays in the GPU's caches, and synchronises its threads
between a colour's reads and writes (two barriers a colour) - the same arithmetic in the
same order as `coloured_sweep`.

`coloured_sweeps` is the entry point (`SimParams.stretch_kernel="pallas"`). On other
back ends it runs the same kernel body in Pallas's interpreter (slow; for tests). It has
no derivative rule: differentiate through the XLA sweeps (`stretch_kernel="xla"`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

_TINY = 1e-12  # as stretch.safe_norm


def _sweeps_kernel(x_ref, w_ref, nbr_ref, rest_ref, lam_ref, scal_ref, xo_ref, lamo_ref, *,
                   sweeps: int, barrier):
  """One garment: x_ref [3, V], w_ref [V], nbr_ref / rest_ref / lam_ref [C, V],
  scal_ref [2] = (alpha_tilde, compression_tilde); writes xo_ref [3, V], lamo_ref [C, V]."""
  num_colours, v = nbr_ref.shape
  lane = jax.lax.broadcasted_iota(jnp.int32, (v,), 0)
  alpha = scal_ref[0]
  comp = scal_ref[1]
  w = w_ref[:]
  xi = [x_ref[r, :] for r in range(3)]
  for r in range(3):
    xo_ref[r, :] = xi[r]
  lam = [lam_ref[k, :] for k in range(num_colours)]
  barrier()
  for _ in range(sweeps):
    for k in range(num_colours):
      j = nbr_ref[k, :]
      # A colour's partner of vertex i is itself when i has no edge of that colour (the
      # model's colour_mask is exactly nbr != i).
      has_edge = j != lane
      xj = [xo_ref[r, j] for r in range(3)]
      wj = w_ref[j]
      d = [xj[r] - xi[r] for r in range(3)]
      dist = jnp.sqrt(jnp.maximum(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], _TINY))
      c = dist - rest_ref[k, :]
      soft = (c < 0.0) & (comp > 0.0)
      denom = w + wj + alpha + jnp.where(soft, comp, 0.0)
      active = has_edge & (denom > 0.0)
      num = c - jnp.where(soft, 0.0, alpha * lam[k])
      dlam = jnp.where(active, num / jnp.where(active, denom, 1.0), 0.0)
      scale = w * dlam / dist
      xi = [xi[r] + scale * d[r] for r in range(3)]
      lam[k] = lam[k] + dlam
      barrier()  # every partner read of this colour is done before anyone writes
      for r in range(3):
        xo_ref[r, :] = xi[r]
      barrier()  # and every write is visible before the next colour reads
  for k in range(num_colours):
    lamo_ref[k, :] = lam[k]


def _on_gpu() -> bool:
  return jax.default_backend() == "gpu"


def coloured_sweeps(x: jax.Array, w: jax.Array, nbr: jax.Array, rest: jax.Array,
                    alpha_tilde: jax.Array, lam: jax.Array, compression_tilde: jax.Array,
                    sweeps: int, num_warps: int = 8) -> tuple[jax.Array, jax.Array]:
  """`sweeps` Gauss-Seidel sweeps of `stretch.coloured_sweep`, fused into one kernel.

  Args:
    x: float32 [3, V] positions; w: float32 [V] inverse masses.
    nbr: int32 [C, V] per-colour partners (itself: none); rest: float32 [C, V].
    alpha_tilde, compression_tilde: scalars as in `stretch.coloured_sweep`.
    lam: float32 [C, V] multipliers of this substep.
    sweeps: static, >= 1. num_warps: static, threads per garment / 32 (GPU only).
  Returns:
    (x float32 [3, V], lam float32 [C, V]), equal to `sweeps` calls of
    `stretch.coloured_sweep` up to float rounding. V is padded to a power of two inside
    (Triton's blocks are powers of two); padded vertices have no edges.
  """
  from jax.experimental import pallas as pl

  num_colours, v = nbr.shape
  vp = 1 << max(int(v - 1).bit_length(), 0)
  if vp != v:
    pad = vp - v
    x = jnp.pad(x, ((0, 0), (0, pad)))
    w = jnp.pad(w, (0, pad))
    fill = jnp.broadcast_to(jnp.arange(v, vp, dtype=nbr.dtype), (num_colours, pad))
    nbr = jnp.concatenate([nbr, fill], axis=1)
    rest = jnp.pad(rest, ((0, 0), (0, pad)))
    lam = jnp.pad(lam, ((0, 0), (0, pad)))
  scal = jnp.stack([jnp.asarray(alpha_tilde, jnp.float32),
                    jnp.asarray(compression_tilde, jnp.float32)])
  gpu = _on_gpu()
  if gpu:
    from jax.experimental.pallas import triton as plgpu
    barrier = plgpu.debug_barrier
    params = dict(compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1))
  else:
    barrier = lambda: None  # the interpreter runs each statement over all lanes at once
    params = dict(interpret=True)
  kernel = functools.partial(_sweeps_kernel, sweeps=int(sweeps), barrier=barrier)
  xo, lamo = pl.pallas_call(
      kernel,
      out_shape=(jax.ShapeDtypeStruct((3, vp), jnp.float32),
                 jax.ShapeDtypeStruct((num_colours, vp), jnp.float32)),
      name="gauss_seidel_sweeps", **params,
  )(x.astype(jnp.float32), w.astype(jnp.float32), nbr.astype(jnp.int32),
    rest.astype(jnp.float32), lam.astype(jnp.float32), scal)
  return xo[:, :v], lamo[:, :v]
