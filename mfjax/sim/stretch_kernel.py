"""The Gauss-Seidel stretch sweeps of one substep (and its Jacobi bending pass) as one GPU
kernel (Pallas, Triton).

`stretch.coloured_sweep` runs each colour as its own XLA pass: with two sweeps of about
nine colours that is ~18 kernels a substep, each reading the batch's positions, partner
tables and multipliers from memory. Here one program per garment keeps its vertices'
positions and stretch multipliers in registers for all sweeps and colours, exchanges
positions through a [3, V] buffer that stays in the GPU's caches, and synchronises its
threads between a colour's reads and writes (two barriers a colour). The bending pass
(`stretch.distance_corrections` over the bending stencils, averaged and relaxed as in
`step._solve`) can follow in the same kernel. The arithmetic and its order are those of
the XLA code it replaces.

`coloured_sweeps` is the entry point (`SimParams.stretch_kernel` "pallas", or the default
"auto" on a GPU). On other back ends it runs the same kernel body in Pallas's interpreter
(slow; for tests). Its derivative is that of the XLA passes (`reference_sweeps`),
recomputed in the backward pass (`jax.custom_vjp`), so `jax.grad` through a rollout works
with either kernel.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mfjax.sim import stretch

_TINY = stretch._TINY  # safe_norm's floor, so both paths round alike


class Bending(NamedTuple):
  """The bending pass's inputs (slot-major incidence lists, as `step._solve` uses them).

  nbr: int32 [K, V]; rest: float32 [K, V]; mask: bool [K, V]; alpha_tilde: scalar
  bend compliance / h^2; relaxation: scalar omega; lam: float32 [K, V] multipliers.
  """
  nbr: jax.Array
  rest: jax.Array
  mask: jax.Array
  alpha_tilde: jax.Array
  relaxation: jax.Array
  lam: jax.Array


def _norm(d):
  return jnp.sqrt(jnp.maximum(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], _TINY))


def _kernel(*refs, sweeps: int, bending: bool, barrier):
  """One garment. Inputs: x [3, V], w [V], nbr / rest / lam [C, V], scal [4] =
  (alpha_tilde, compression_tilde, bend alpha_tilde, omega), and with bending
  bend nbr / rest / active (float 0/1) / lam [K, V]. Outputs: x [3, V], lam [C, V] and
  with bending its lam [K, V]."""
  if bending:
    (x_ref, w_ref, nbr_ref, rest_ref, lam_ref, scal_ref, bnbr_ref, brest_ref, bact_ref,
     blam_ref, xo_ref, lamo_ref, blamo_ref) = refs
  else:
    x_ref, w_ref, nbr_ref, rest_ref, lam_ref, scal_ref, xo_ref, lamo_ref = refs
  num_colours, v = nbr_ref.shape
  lane = jax.lax.broadcasted_iota(jnp.int32, (v,), 0)
  alpha, comp = scal_ref[0], scal_ref[1]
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
      d = [xo_ref[r, j] - xi[r] for r in range(3)]
      wj = w_ref[j]
      dist = _norm(d)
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
  if bending:
    # Jacobi: every stencil reads the positions the sweeps left (the buffer is not
    # written again until the end), the corrections are summed, averaged and relaxed.
    balpha, omega = scal_ref[2], scal_ref[3]
    free = w > 0.0
    dx = [jnp.zeros_like(w) for _ in range(3)]
    count = jnp.zeros_like(w)
    for k in range(bnbr_ref.shape[0]):
      j = bnbr_ref[k, :]
      d = [xo_ref[r, j] - xi[r] for r in range(3)]
      dist = _norm(d)
      c = dist - brest_ref[k, :]
      denom = w + w_ref[j] + balpha
      active = (bact_ref[k, :] > 0.0) & (denom > 0.0)
      lk = blam_ref[k, :]
      dlam = jnp.where(active, (c - balpha * lk) / jnp.where(active, denom, 1.0), 0.0)
      scale = w * dlam / dist
      dx = [dx[r] + scale * d[r] for r in range(3)]
      count = count + (active & free).astype(jnp.float32)
      blamo_ref[k, :] = lk + dlam
    count = jnp.maximum(count, 1.0)
    barrier()
    for r in range(3):
      xo_ref[r, :] = xi[r] + omega * (dx[r] / count)


def reference_sweeps(x, w, nbr, rest, alpha_tilde, lam, compression_tilde, sweeps: int,
                     bending: Bending | None = None):
  """The XLA passes the kernel fuses (`stretch.coloured_sweep` x sweeps, then the relaxed
  Jacobi bending pass); same arguments and results as `coloured_sweeps`. `step._solve`
  runs these with `stretch_kernel="xla"`."""
  mask = nbr != jnp.arange(nbr.shape[1], dtype=nbr.dtype)
  for _ in range(sweeps):
    x, lam = stretch.coloured_sweep(x, w, nbr, rest, mask, alpha_tilde, lam,
                                    compression_tilde)
  if bending is None:
    return x, lam
  dxb, cb, lam_b = stretch.distance_corrections(x, w, bending.nbr, bending.rest, bending.mask,
                                                bending.alpha_tilde, bending.lam)
  return x + bending.relaxation * (dxb / jnp.maximum(cb, 1.0)[None]), lam, lam_b


def uses_kernel(name: str) -> bool:
  """Whether `SimParams.stretch_kernel` `name` runs the fused kernel: "pallas" always,
  "auto" when JAX's default back end is a GPU (on an H100 the kernel ran a substep's
  sweeps 2.1x faster than the XLA passes, with equal results), "xla" never."""
  if name == "auto":
    return jax.default_backend() == "gpu"
  return name == "pallas"


def resolved(params) -> str:
  """The stretch pass `SimParams` `params` runs: "pallas" (the fused kernel: Gauss-Seidel
  with `uses_kernel(params.stretch_kernel)`) or "xla"."""
  fused = params.stretch_solver == "gauss_seidel" and uses_kernel(params.stretch_kernel)
  return "pallas" if fused else "xla"


def block_size(v: int) -> int:
  """The kernel's block length for V vertices: the next power of two (Triton's blocks).
  Inputs of another length are padded to it every substep; that measured cheaper than a
  power-of-two vertex capacity for the whole step (bench_sim, 1984 vertices, batch 1024:
  1.19e9 against 1.12e9 vertex-substeps/s [H100])."""
  return 1 << max(int(v - 1).bit_length(), 0)


def default_num_warps(v: int) -> int:
  """Threads per garment / 32 for V vertices: four vertices a thread, 4 to 32 warps. On an
  H100 at V = 1984 (block 2048, batch 1024, with bending) 16 warps ran the kernel in
  0.50 ms, 8 in 0.92 ms and 4 in 1.07 ms (the XLA sweeps: 1.05 ms)."""
  return int(min(32, max(4, block_size(v) // 128)))


def coloured_sweeps(x: jax.Array, w: jax.Array, nbr: jax.Array, rest: jax.Array,
                    alpha_tilde: jax.Array, lam: jax.Array, compression_tilde: jax.Array,
                    sweeps: int, bending: Bending | None = None,
                    num_warps: int | None = None):
  """`sweeps` Gauss-Seidel sweeps of `stretch.coloured_sweep` (then, given `bending`, the
  relaxed Jacobi bending pass of `step._solve`), fused into one kernel.

  Args:
    x: float32 [3, V] positions; w: float32 [V] inverse masses.
    nbr: int32 [C, V] per-colour partners (itself: none); rest: float32 [C, V].
    alpha_tilde, compression_tilde: scalars as in `stretch.coloured_sweep`.
    lam: float32 [C, V] stretch multipliers of this substep.
    sweeps: static, >= 1.
    bending: optional `Bending`.
    num_warps: static, threads per garment / 32 (GPU only); None: `default_num_warps`.
  Returns:
    (x float32 [3, V], lam float32 [C, V]) and, given `bending`, its new lam [K, V] as a
    third element; equal to `reference_sweeps` up to float rounding, with its gradient.
  """
  f32 = jnp.float32
  floats = (x.astype(f32), w.astype(f32), rest.astype(f32), jnp.asarray(alpha_tilde, f32),
            lam.astype(f32), jnp.asarray(compression_tilde, f32))
  if bending is not None:
    floats += (bending.rest.astype(f32), jnp.asarray(bending.alpha_tilde, f32),
               jnp.asarray(bending.relaxation, f32), bending.lam.astype(f32))
    ints = (nbr.astype(jnp.int32), bending.nbr.astype(jnp.int32), bending.mask)
  else:
    ints = (nbr.astype(jnp.int32),)
  if num_warps is None:
    num_warps = default_num_warps(nbr.shape[1])
  return _differentiable(int(sweeps), int(num_warps), floats, ints)


def _unpack(floats, ints):
  x, w, rest, alpha, lam, comp = floats[:6]
  bending = None
  if len(floats) > 6:
    brest, balpha, bom, blam = floats[6:]
    bending = Bending(ints[1], brest, ints[2], balpha, bom, blam)
  return x, w, ints[0], rest, alpha, lam, comp, bending


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _differentiable(sweeps, num_warps, floats, ints):
  x, w, nbr, rest, alpha, lam, comp, bending = _unpack(floats, ints)
  return _fused(x, w, nbr, rest, alpha, lam, comp, sweeps, bending, num_warps)


def _differentiable_fwd(sweeps, num_warps, floats, ints):
  return _differentiable(sweeps, num_warps, floats, ints), (floats, ints)


def _differentiable_bwd(sweeps, num_warps, res, cotangent):
  floats, ints = res

  def ref(fl):
    x, w, nbr, rest, alpha, lam, comp, bending = _unpack(fl, ints)
    return reference_sweeps(x, w, nbr, rest, alpha, lam, comp, sweeps, bending)

  _, vjp = jax.vjp(ref, floats)
  (d_floats,) = vjp(tuple(cotangent))
  return d_floats, jax.tree.map(lambda a: None, ints)


_differentiable.defvjp(_differentiable_fwd, _differentiable_bwd)


def _fused(x, w, nbr, rest, alpha_tilde, lam, compression_tilde, sweeps, bending, num_warps):
  """The pallas_call behind `coloured_sweeps` (no derivative rule; float32 and int32
  inputs, as `coloured_sweeps` passes them)."""
  from jax.experimental import pallas as pl

  num_colours, v = nbr.shape
  vp = block_size(v)
  pad = vp - v
  f32 = jnp.float32

  def pad_cols(a, fill=0):
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, pad)], constant_values=fill) if pad else a

  def pad_nbr(a):
    if not pad:
      return a
    own = jnp.broadcast_to(jnp.arange(v, vp, dtype=jnp.int32), (a.shape[0], pad))
    return jnp.concatenate([a, own], axis=1)

  zero = jnp.zeros((), f32)
  scal = jnp.stack([alpha_tilde, compression_tilde,
                    zero if bending is None else bending.alpha_tilde,
                    zero if bending is None else bending.relaxation])
  args = [pad_cols(x), pad_cols(w), pad_nbr(nbr), pad_cols(rest), pad_cols(lam), scal]
  out_shape = [jax.ShapeDtypeStruct((3, vp), f32),
               jax.ShapeDtypeStruct((num_colours, vp), f32)]
  if bending is not None:
    args += [pad_nbr(bending.nbr), pad_cols(bending.rest), pad_cols(bending.mask.astype(f32)),
             pad_cols(bending.lam)]
    out_shape.append(jax.ShapeDtypeStruct((bending.nbr.shape[0], vp), f32))
  if jax.default_backend() == "gpu":
    from jax.experimental.pallas import triton as plgpu
    barrier = plgpu.debug_barrier
    params = dict(compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1))
  else:
    barrier = lambda: None  # the interpreter runs each statement over all lanes at once
    params = dict(interpret=True)
  kernel = functools.partial(_kernel, sweeps=int(sweeps), bending=bending is not None,
                             barrier=barrier)
  outs = pl.pallas_call(kernel, out_shape=tuple(out_shape), name="gauss_seidel_sweeps",
                        **params)(*args)
  return tuple(o[:, :v] for o in outs)
