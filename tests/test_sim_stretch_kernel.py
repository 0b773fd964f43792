"""The fused Gauss-Seidel kernel (`sim.stretch_kernel`) against the XLA sweeps it replaces.

On the CPU the kernel body runs in Pallas's interpreter: the same statements over all
lanes at once, so these tests check the kernel's arithmetic, its padding to a power of
two and its batching, not the GPU's barriers (those need a GPU run of the kernel against
the XLA sweeps; see the issue notes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import sim
from mfjax.sim import stretch, stretch_kernel


@pytest.fixture(scope="module")
def cloth():
  v, f, _ = sim.two_layer_cloth(9, 7, 0.03)       # 112 vertices: not a power of two
  model = sim.build_model(v, f, sim.SimParams())
  return v, f, model


def _xla_sweeps(model, x, w, lam, at, ct, sweeps):
  for _ in range(sweeps):
    x, lam = stretch.coloured_sweep(x, w, model.colour_nbr, model.colour_rest,
                                    model.colour_mask, at, lam, ct)
  return x, lam


def test_colour_mask_is_partner_not_self(cloth):
  # The kernel derives "has an edge of this colour" from nbr != i instead of reading the mask.
  _, _, model = cloth
  nbr = np.asarray(model.colour_nbr)
  assert np.array_equal(np.asarray(model.colour_mask), nbr != np.arange(nbr.shape[1]))


@pytest.mark.parametrize("sweeps,at,ct", [(1, 0.0, 0.0), (2, 0.0, 1e5), (3, 50.0, 0.0)])
def test_kernel_equals_xla_sweeps(cloth, sweeps, at, ct):
  _, _, model = cloth
  rng = np.random.default_rng(sweeps)
  x0 = np.asarray(model.rest_positions).T
  x = jnp.asarray((x0 + 0.004 * rng.standard_normal(x0.shape)).astype(np.float32))
  w = model.inv_mass.at[rng.choice(x0.shape[1], 4, replace=False)].set(0.0)
  lam = jnp.asarray(1e-4 * rng.standard_normal(model.colour_rest.shape), jnp.float32)
  xr, lr = _xla_sweeps(model, x, w, lam, at, ct, sweeps)
  xk, lk = jax.jit(lambda x, w, lam: stretch_kernel.coloured_sweeps(
      x, w, model.colour_nbr, model.colour_rest, at, lam, ct, sweeps=sweeps))(x, w, lam)
  assert xk.shape == xr.shape and lk.shape == lr.shape
  assert float(jnp.max(jnp.abs(xr - x))) > 1e-4          # the sweeps did move the cloth
  np.testing.assert_allclose(np.asarray(xk), np.asarray(xr), atol=1e-6)
  np.testing.assert_allclose(np.asarray(lk), np.asarray(lr), atol=1e-7)
  # Held vertices (w = 0) do not move.
  held = np.asarray(w) == 0.0
  np.testing.assert_array_equal(np.asarray(xk)[:, held], np.asarray(x)[:, held])


def test_kernel_with_bending_equals_xla_passes(cloth):
  _, _, model = cloth
  rng = np.random.default_rng(3)
  x0 = np.asarray(model.rest_positions).T
  x = jnp.asarray((x0 + 0.004 * rng.standard_normal(x0.shape)).astype(np.float32))
  w = model.inv_mass.at[:2].set(0.0)
  lam = jnp.zeros(model.colour_rest.shape, jnp.float32)
  bn, br, bm = model.bend_nbr.T, model.bend_rest.T, model.bend_mask.T
  lam_b = jnp.asarray(1e-4 * rng.standard_normal(br.shape), jnp.float32)
  ab, om = 30.0, 1.3
  xr, lr = _xla_sweeps(model, x, w, lam, 0.0, 1e5, 2)
  dxb, cb, lbr = stretch.distance_corrections(xr, w, bn, br, bm, ab, lam_b)
  xr = xr + om * (dxb / jnp.maximum(cb, 1.0)[None])
  xk, lk, lbk = jax.jit(lambda x: stretch_kernel.coloured_sweeps(
      x, w, model.colour_nbr, model.colour_rest, 0.0, lam, 1e5, sweeps=2,
      bending=stretch_kernel.Bending(bn, br, bm, ab, om, lam_b)))(x)
  assert float(jnp.max(jnp.abs(dxb))) > 1e-5              # bending did act
  np.testing.assert_allclose(np.asarray(xk), np.asarray(xr), atol=1e-6)
  np.testing.assert_allclose(np.asarray(lk), np.asarray(lr), atol=1e-7)
  np.testing.assert_allclose(np.asarray(lbk), np.asarray(lbr), atol=1e-7)


def test_kernel_vmaps_over_garments(cloth):
  _, _, model = cloth
  rng = np.random.default_rng(7)
  x0 = np.asarray(model.rest_positions).T
  xs = jnp.asarray((x0[None] + 0.004 * rng.standard_normal((3,) + x0.shape)).astype(np.float32))
  lam = jnp.zeros(model.colour_rest.shape, jnp.float32)
  f = jax.jit(jax.vmap(lambda x: stretch_kernel.coloured_sweeps(
      x, model.inv_mass, model.colour_nbr, model.colour_rest, 0.0, lam, 1e5, sweeps=2)))
  xk, _ = f(xs)
  for b in range(3):
    xr, _ = _xla_sweeps(model, xs[b], model.inv_mass, lam, 0.0, 1e5, 2)
    np.testing.assert_allclose(np.asarray(xk[b]), np.asarray(xr), atol=1e-6)


def test_rollout_with_the_kernel_equals_xla(cloth):
  v, f, model = cloth
  frames = 6
  pos = np.tile(v[0] + np.array([0.0, 0.0, 0.1], np.float32), (frames, 2, 1)).astype(np.float32)
  pos[:, 0, 2] = v[0, 2] + np.linspace(0.0, 0.1, frames)
  on = np.zeros((frames, 2), bool)
  on[:, 0] = True
  ctrl = sim.Control(jnp.asarray(pos), jnp.asarray(on))
  out = {}
  for kernel in ("xla", "pallas"):
    m = model.replace(params=model.params.replace(stretch_kernel=kernel))
    s, _ = jax.jit(lambda m, s, c: sim.rollout(m, s, c, record_every=frames))(
        m, sim.init(m, jnp.asarray(v) + jnp.array([0.0, 0.0, 0.02])), ctrl)
    assert not int(s.error_bits) & sim.NONFINITE
    out[kernel] = np.asarray(s.positions)
  assert np.abs(out["xla"] - np.asarray(v)).max() > 1e-3
  np.testing.assert_allclose(out["pallas"], out["xla"], atol=1e-5)


def test_params_reject_unknown_kernel():
  with pytest.raises(ValueError, match="stretch_kernel"):
    sim.SimParams(stretch_kernel="cuda").validate()


def test_kernel_gradient_is_the_xla_passes_gradient(cloth):
  _, _, model = cloth
  rng = np.random.default_rng(5)
  x0 = np.asarray(model.rest_positions).T
  x = jnp.asarray((x0 + 0.004 * rng.standard_normal(x0.shape)).astype(np.float32))
  lam = jnp.zeros(model.colour_rest.shape, jnp.float32)
  bend = lambda: stretch_kernel.Bending(model.bend_nbr.T, model.bend_rest.T, model.bend_mask.T,
                                        30.0, 1.0, jnp.zeros(model.bend_rest.T.shape))
  target = jnp.asarray(rng.standard_normal(x0.shape).astype(np.float32))

  def loss(fn):
    def f(x, rest):
      out = fn(x, model.inv_mass, model.colour_nbr, rest, 0.0, lam, 1e5, 2, bend())
      return jnp.sum(out[0] * target) + jnp.sum(out[2])
    return f

  gk = jax.jit(jax.grad(loss(stretch_kernel.coloured_sweeps), argnums=(0, 1)))(x, model.colour_rest)
  gr = jax.jit(jax.grad(loss(stretch_kernel.reference_sweeps), argnums=(0, 1)))(x, model.colour_rest)
  for a, b in zip(gk, gr):
    assert float(jnp.max(jnp.abs(b))) > 1e-3
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_auto_kernel_follows_the_back_end(monkeypatch):
  # "auto" (the default) fuses the sweeps on a GPU and keeps the XLA passes elsewhere.
  assert sim.SimParams().stretch_kernel == "auto"
  assert stretch_kernel.uses_kernel("pallas") and not stretch_kernel.uses_kernel("xla")
  assert stretch_kernel.uses_kernel("auto") == (jax.default_backend() == "gpu")
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  assert stretch_kernel.uses_kernel("auto")
  assert stretch_kernel.resolved(sim.SimParams()) == "pallas"
  assert stretch_kernel.resolved(sim.SimParams(stretch_solver="jacobi")) == "xla"
  monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
  assert not stretch_kernel.uses_kernel("auto")


def test_default_num_warps_is_four_vertices_a_thread():
  assert [stretch_kernel.default_num_warps(v) for v in (100, 600, 1984, 2048, 2049, 9000)] == \
      [4, 8, 16, 16, 32, 32]
