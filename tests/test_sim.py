"""Tests of the XPBD cloth simulator against analytic results and brute-force NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import sim
from mfjax.sim import collision

G = 9.81


def _controls(pos, on):
  return sim.Control(jnp.asarray(pos, jnp.float32), jnp.asarray(on, bool))


def _idle(t, g=2):
  return _controls(np.zeros((t, g, 3)), np.zeros((t, g), bool))


FAST = dict(substeps=5, collision_every=5, tether_iterations=2)


@pytest.fixture(scope="module")
def grid_run():
  """A 4 x 4 grid cloth (no self-collision) and one compiled 30-step rollout."""
  v, f = sim.grid_cloth(4, 4, 0.02, z=0.0)
  run = jax.jit(lambda m, s, c: sim.rollout(m, s, c, self_collision=False))
  return v, f, run


def test_free_fall_matches_analytic(grid_run):
  v, f, run = grid_run
  m = sim.build_model(v, f, sim.SimParams(damping=0.0))
  steps = 12                                   # of 30; it lands on the table later
  s, frames = run(m, sim.init(m, v + np.array([0, 0, 0.5], np.float32)), _idle(30))
  h = float(m.params.dt) / m.params.substeps
  n = np.arange(1, steps + 1) * m.params.substeps
  # Symplectic Euler: z_n = z0 - g h^2 n (n + 1) / 2, which tends to z0 - g t^2 / 2.
  # Velocities are position differences, so float32 rounding (~3e-8 m at z ~ 0.5) adds
  # up to a few 1e-4 m over 180 substeps.
  expect = 0.5 - G * h * h * n * (n + 1) / 2
  got = np.asarray(frames[:steps, :, 2])
  np.testing.assert_allclose(got, np.broadcast_to(expect[:, None], got.shape), atol=3e-4)
  assert np.ptp(got, axis=1).max() < 1e-6                     # rigid translation
  t = n * h
  np.testing.assert_allclose(got.mean(1), 0.5 - 0.5 * G * t * t, atol=G * h * t.max())
  assert int(s.error_bits) == 0


def test_table_coulomb_stopping_distance(grid_run):
  v, f, run = grid_run
  mu = 0.4
  m = sim.build_model(v, f, sim.SimParams(damping=0.0, friction_static=mu, friction_kinetic=mu))
  v0 = 1.0
  s = sim.init(m, velocities=np.tile([v0, 0.0, 0.0], (len(v), 1)))
  s, frames = run(m, s, _idle(30))
  dist = float(np.mean(np.asarray(s.positions[:, 0]) - v[:, 0]))
  expect = v0 * v0 / (2 * mu * G)
  assert abs(dist - expect) < 0.03 * expect, (dist, expect)
  assert float(jnp.abs(s.velocities).max()) < 1e-3          # stopped and stays (static)
  assert float(s.positions[:, 2].min()) >= 0.0


def test_two_layer_drop_stays_two_layers():
  nx = ny = 10
  v, f, layer = sim.two_layer_cloth(nx, ny, 0.02, gap=0.004)
  m = sim.build_model(v, f)
  s = sim.init(m, v + np.array([0, 0, 0.05], np.float32), separate_iterations=30)
  run = jax.jit(sim.rollout)
  builds = []
  for _ in range(4):                                  # 40 steps, checked every 10
    s, _ = run(m, s, _idle(10))
    builds.append(int(s.neighbour_builds))
    # The kept neighbour list holds every pair in contact (brute force), though it is
    # rebuilt only when needed.
    xs = np.asarray(s.positions)
    want = _brute_pairs(xs, float(m.params.collision_distance), np.asarray(m.exclude_nbr))
    nbr, mask = np.asarray(s.collision_nbr), np.asarray(s.collision_mask)
    got = {(i, int(nbr[k, i])) for k, i in zip(*np.nonzero(mask))}
    assert want <= got
  per_step = m.params.substeps // m.params.collision_every
  assert 0 < builds[0] < 10 * per_step          # falling: fewer builds than the schedule
  assert builds[-1] - builds[-2] < 5            # settled: (almost) no rebuilds
  x = np.asarray(s.positions)
  top = np.nonzero(layer == 1)[0]
  # bottom twin of top vertex k: the same (x, y) in the other layer.
  bottom = np.nonzero(layer == 0)[0]
  twin = bottom[np.argmin(np.linalg.norm(v[top][:, None, :2] - v[bottom][None, :, :2], axis=-1), 1)]
  # Pairs within two edge rings of a seam are excluded from collision (the seam keeps them).
  col = top % nx
  inner = (col >= 3) & (col <= nx - 4)
  assert inner.sum() >= 30
  assert np.all(x[top[inner], 2] > x[twin[inner], 2] + 0.5 * float(m.params.collision_distance))
  assert np.all(x[top, 2] >= x[twin, 2])
  assert x[:, 2].min() >= 0.0 and x[:, 2].max() < 0.03
  assert float(jnp.linalg.norm(s.velocities, axis=1).max()) < 0.05   # settled in 0.67 s
  assert not sim.check_overflow(s)


def _brute_pairs(x, cutoff, exclude):
  d = np.linalg.norm(x[:, None] - x[None], axis=-1)
  ok = (d < cutoff) & ~np.eye(len(x), dtype=bool)
  for i, row in enumerate(exclude):
    ok[i, row[row >= 0]] = False
  return {(i, j) for i, j in zip(*np.nonzero(ok))}


def test_hash_pairs_equal_brute_force():
  rng = np.random.default_rng(0)
  v, f, _ = sim.two_layer_cloth(8, 8, 0.02, gap=0.006)
  m = sim.build_model(v, f, cell_capacity=32, neighbour_capacity=48)
  x = v + rng.normal(0, 0.006, v.shape).astype(np.float32)   # crumpled
  cutoff = 0.018
  nbr, mask, cov, nov, mc, mn = jax.jit(collision.build_neighbours, static_argnums=(4, 5))(
      jnp.asarray(x), m.vertex_mask, m.exclude_nbr, cutoff, m.cell_capacity,
      m.neighbour_capacity)
  assert not bool(cov) and not bool(nov)
  got = {(i, int(j)) for i in range(len(x)) for j, ok in zip(np.asarray(nbr[i]), np.asarray(mask[i])) if ok}
  want = _brute_pairs(x, cutoff, np.asarray(m.exclude_nbr))
  assert len(want) > 50
  assert got == want
  # The contact pass skips unused slots: the same sum as over all K slots (up to float
  # rounding of a differently fused computation), in a batch too, with the same gradient.
  x0 = jnp.asarray(v.T)
  args = (jnp.asarray(x.T), x0, m.inv_mass, nbr.T, mask.T, 0.012, 0.4)
  assert int(np.sum(np.any(np.asarray(mask), axis=0))) < m.neighbour_capacity
  # (jitted: op-by-op dispatch of these passes costs tens of seconds on the CPU)
  fast1, full1 = jax.jit(collision.collision_corrections), jax.jit(collision._corrections_all_slots)
  for a, b in zip(fast1(*args), full1(*args)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
  batched = (jnp.stack([args[0], args[0][::-1]]),) + args[1:3] + (jnp.stack([args[3]] * 2),
                                                               jnp.stack([args[4]] * 2))
  fast = jax.jit(jax.vmap(collision.collision_corrections, in_axes=(0, None, None, 0, 0, None, None)))
  full = jax.jit(jax.vmap(collision._corrections_all_slots, in_axes=(0, None, None, 0, 0, None, None)))
  for a, b in zip(fast(*batched, 0.012, 0.4), full(*batched, 0.012, 0.4)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
  # The accelerators' batch rule (one branch for the batch, from the slots any garment
  # uses), run here on the CPU; and every bucket, with the slot count given directly.
  used = np.nonzero(np.any(np.asarray(batched[4]), axis=(0, 2)))[0]
  n_used = collision.slots_in_use(batched[4])
  assert int(n_used) == used.max() + 1
  rule = jax.jit(jax.vmap(collision._corrections_first_slots,
                          in_axes=(0, None, None, 0, 0, None, None, None)))
  want = full(*batched, 0.012, 0.4)
  for n in {int(n_used), m.neighbour_capacity}:
    for a, b in zip(rule(*batched, 0.012, 0.4, n), want):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
  short = rule(*batched, 0.012, 0.4, 1)  # too few slots: a different (smaller) sum
  assert int(n_used) > 1 and not np.allclose(np.asarray(short[1]), np.asarray(want[1]))
  # The CPU's path (a loop over the slots in use, the fast functions above on this
  # machine): the all-slot sum, and a smaller one when cut short.
  loop = jax.jit(collision._corrections_used_slots)
  for a, b in zip(loop(*args, n_used), full1(*args)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9)
  assert not np.allclose(np.asarray(loop(*args, 1)[1]), np.asarray(full1(*args)[1]))
  assert collision._slot_buckets(16) == (0, 1, 2, 4, 8, 16)
  assert collision._slot_buckets(48) == (0, 1, 2, 4, 8, 16, 32, 48)
  loss = lambda f: lambda y: jnp.sum(f(y, *args[1:])[0] ** 2)
  np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(loss(collision.collision_corrections)))(args[0])),
                             np.asarray(jax.jit(jax.grad(loss(collision._corrections_all_slots)))(args[0])),
                             atol=1e-9)


def test_tiny_capacity_sets_overflow_bits():
  v, f, _ = sim.two_layer_cloth(8, 8, 0.02, gap=0.004)
  small = sim.build_model(v, f, sim.SimParams(**FAST), cell_capacity=1, neighbour_capacity=16)
  init = jax.jit(sim.init)
  s, _ = jax.jit(sim.rollout)(small, init(small), _idle(1))
  assert int(s.error_bits) & sim.CELL_OVERFLOW
  assert sim.check_overflow(s)
  roomy = sim.build_model(v, f, cell_capacity=64, neighbour_capacity=2)
  *_, cov, nov, mc, mn = jax.jit(collision.build_neighbours, static_argnums=(4, 5))(
      roomy.rest_positions, roomy.vertex_mask, roomy.exclude_nbr, 0.03, 64, 2)
  assert not bool(cov) and bool(nov) and int(mn) > 2
  # The host driver reallocates and redoes the chunk until no overflow remains.
  s2, frames, grown = sim.rollout_with_retry(small, init(small), _idle(4), chunk_steps=2)
  assert not sim.check_overflow(s2) and frames.shape == (4, v.shape[0], 3)
  assert grown.cell_capacity > 1 and grown.neighbour_capacity > 1


def test_larger_collision_capacities_change_no_frame():
  # gen_data rounds the collision capacities up so shards share a compilation; the extra
  # slots must be inert. Bit for bit with XLA's default flags (here, and a res-2000 pants
  # shard with a capacity retry: the same bytes); the suite's fast-compile flags let the
  # shapes change the rounding of a float (5e-7 m here), hence the tolerance.
  v, f, _ = sim.two_layer_cloth(8, 8, 0.02, gap=0.004)
  t = 10
  pos = np.zeros((t, 2, 3), np.float32)
  pos[:, 0] = v[0] + np.linspace(0.0, 0.06, t)[:, None] * np.array([1.0, 0.0, 1.0])
  on = np.zeros((t, 2), bool)
  on[:, 0] = True
  run = jax.jit(sim.rollout)
  frames = []
  for cell, nbr in ((13, 21), (16, 24), (24, 32)):
    m = sim.build_model(v, f, sim.SimParams(**FAST), cell_capacity=cell, neighbour_capacity=nbr)
    s, fr = run(m, sim.init(m), _controls(pos, on))
    assert not sim.check_overflow(s)
    frames.append(np.asarray(fr))
  assert np.abs(frames[0] - frames[0][0]).max() > 1e-3  # the cloth moved
  for fr in frames[1:]:
    np.testing.assert_allclose(fr, frames[0], rtol=0, atol=1e-5)


def test_batch_equivalence_and_no_recompile():
  meshes = [sim.grid_cloth(5, 4, 0.02, z=0.03), sim.grid_cloth(7, 6, 0.02, z=0.03)]
  model, mask = sim.build_batch(meshes, sim.SimParams(**FAST))
  assert mask.shape == (2, 42) and mask[0].sum() == 20
  t = 12
  pos = np.zeros((t, 2, 3), np.float32)
  pos[:, 0] = meshes[0][0][0] + np.linspace(0, 0.05, t)[:, None] * np.array([0, 0, 1])
  on = np.zeros((t, 2), bool)
  on[:, 0] = True
  ctrl = _controls(pos, on)
  run = jax.jit(jax.vmap(sim.rollout, in_axes=(0, 0, None)))
  sb, fb = run(model, jax.vmap(sim.init)(model), ctrl)
  caps = dict(cell_capacity=model.cell_capacity, neighbour_capacity=model.neighbour_capacity)
  alone = sim.build_model(*meshes[0], sim.SimParams(**FAST), **caps)
  sa, fa = jax.jit(sim.rollout)(alone, sim.init(alone), ctrl)
  np.testing.assert_allclose(np.asarray(fb[0, :, :20]), np.asarray(fa), atol=2e-6)
  assert int(sb.error_bits[0]) == int(sa.error_bits)
  # The padded vertices never move.
  np.testing.assert_array_equal(np.asarray(fb[0, -1, 20:]), np.asarray(model.rest_positions[0, 20:]))
  run(model, jax.vmap(sim.init)(model), ctrl)
  assert run._cache_size() == 1


def test_init_batch_equals_init_per_garment_and_compiles_once():
  from mfjax.sim import driver
  meshes = [sim.two_layer_cloth(4, 4, 0.03, gap=0.002)[:2], sim.two_layer_cloth(5, 3, 0.03, gap=0.002)[:2]]
  model, mask = sim.build_batch(meshes, sim.SimParams(**FAST))
  x = np.asarray(model.rest_positions) + np.array([0.0, 0.0, 0.01], np.float32)
  for pos in (None, x):
    batch = sim.init_batch(model, pos, separate_iterations=3)
    for b in range(2):
      one = jax.tree.map(lambda a: a[b], model)
      ref = sim.init(one, None if pos is None else pos[b], separate_iterations=3)
      np.testing.assert_allclose(np.asarray(batch.positions[b]), np.asarray(ref.positions), atol=1e-6)
    # Layers 2 mm apart are pushed apart (the positions differ from the start).
    assert not np.allclose(np.asarray(batch.positions), np.asarray(model.rest_positions) + (0 if pos is None else 0.01))
  f = driver._init_batch_fn(3)
  n = f._cache_size()
  sim.init_batch(model, x + 0.02, separate_iterations=3)
  assert f._cache_size() == n


def test_random_garments_random_grasps_stay_sane():
  rng = np.random.default_rng(1)
  meshes = []
  for _ in range(100):
    nx, ny = rng.integers(4, 8, size=2)
    v, f, _ = sim.two_layer_cloth(int(nx), int(ny), float(rng.uniform(0.015, 0.025)))
    meshes.append((v, f))
  model, mask = sim.build_batch(meshes, sim.SimParams(**FAST))
  t = 30
  ctrl_pos = np.zeros((100, t, 2, 3), np.float32)
  ctrl_on = np.zeros((100, t, 2), bool)
  for b, (v, f) in enumerate(meshes):
    for g in range(2):
      k = rng.integers(len(v))
      target = v[k] + rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.15])
      a = np.clip(np.linspace(-0.2, 1.2, t), 0, 1)[:, None]
      ctrl_pos[b, :, g] = (1 - a) * v[k] + a * target
      ctrl_on[b, : int(rng.integers(10, t)), g] = rng.random() < 0.8
  ctrl = sim.Control(jnp.asarray(ctrl_pos.swapaxes(0, 1)), jnp.asarray(ctrl_on.swapaxes(0, 1)))
  run = jax.jit(jax.vmap(sim.rollout, in_axes=(0, 0, 1)))
  s, frames = run(model, jax.vmap(sim.init)(model), ctrl)
  x = np.asarray(s.positions)
  assert np.all(np.isfinite(x))
  bits = np.asarray(s.error_bits)
  speed = np.linalg.norm(np.asarray(s.velocities), axis=-1)
  ok = (bits & sim.NONFINITE) == 0
  # No energy blow-up: speeds bounded and nothing thrown away from where it was.
  assert np.all(speed[ok] < 3.0)
  assert np.all(x[..., 2] >= -1e-6)
  assert np.abs(x[..., :2]).max() < 0.5 and x[..., 2].max() < 0.5
  # The error bits report what they claim: an unstable garment is flagged.
  fast = (speed * mask).max(axis=1) > float(model.params.max_speed[0])
  assert np.all(bits[fast] & sim.NONFINITE)


# The fused kernel's backward pass is the XLA passes' (custom_vjp), so its gradient equals
# the XLA kernel's.
@pytest.fixture(scope="module")
def rollout_grads():
  return {}


@pytest.mark.parametrize("kernel", ["xla", "pallas"])
def test_grad_through_short_rollout_is_finite_and_nonzero(kernel, rollout_grads):
  v, f = sim.grid_cloth(4, 4, 0.02, z=0.0)
  m = sim.build_model(v, f, sim.SimParams(**FAST, stretch_solver="gauss_seidel",
                                          stretch_kernel=kernel))
  s0 = sim.init(m)
  t = 3
  on = jnp.zeros((t, 2), bool).at[:, 0].set(True)

  def loss(path):
    ctrl = sim.Control(path, on)
    s, _ = sim.rollout(m, s0, ctrl)
    return jnp.sum(s.positions[:, 2]) + jnp.sum(s.positions[:, 0] ** 2)

  path = jnp.tile(jnp.asarray(np.array([v[0], v[-1]]))[None], (t, 1, 1))
  path = path.at[:, 0, 2].add(jnp.linspace(0.01, 0.04, t)).at[:, 0, 0].add(0.01)
  grad = jax.jit(jax.grad(loss))(path)
  assert np.all(np.isfinite(np.asarray(grad)))
  assert float(jnp.abs(grad[:, 0]).max()) > 1e-3
  np.testing.assert_array_equal(np.asarray(grad[:, 1]), 0.0)   # gripper 1 holds nothing
  rollout_grads[kernel] = np.asarray(grad)
  if len(rollout_grads) == 2:
    np.testing.assert_allclose(rollout_grads["pallas"], rollout_grads["xla"], rtol=1e-4,
                               atol=1e-6)


def test_bad_input_errors():
  v, f = sim.grid_cloth(3, 3, 0.02)
  with pytest.raises(ValueError, match="vertices"):
    sim.build_model(v[:, :2], f)
  with pytest.raises(ValueError, match="face indices"):
    sim.build_model(v, f + 100)
  bad = v.copy()
  bad[0, 0] = np.nan
  with pytest.raises(ValueError, match="NaN"):
    sim.build_model(bad, f)
  with pytest.raises(ValueError, match="divisible"):
    sim.build_model(v, f, sim.SimParams(substeps=10, collision_every=3))
  m = sim.build_model(v, f)
  with pytest.raises(ValueError, match="positions"):
    sim.init(m, np.zeros((20, 3)))


def test_edge_colouring_is_proper_with_degree_plus_one_colours():
  from mfjax.sim.stretch import edge_colouring
  rng = np.random.default_rng(3)
  for _ in range(60):
    # Dense random graphs: greedy alone often runs out of max-degree + 1 colours, so the
    # Misra-Gries step is exercised.
    n = int(rng.integers(6, 30))
    e = np.argwhere(np.triu(rng.random((n, n)) < rng.uniform(0.3, 0.9), 1))
    if len(e) == 0:
      continue
    deg = int(np.bincount(e.ravel(), minlength=n).max())
    col = edge_colouring(e, n, deg + 1)
    assert col.min() >= 0 and col.max() <= deg
    for v in range(n):
      at_v = col[(e[:, 0] == v) | (e[:, 1] == v)]
      assert len(np.unique(at_v)) == len(at_v)
  with pytest.raises(ValueError, match="colours"):
    edge_colouring(np.array([[0, 1], [0, 2], [0, 3]]), 4, 3)
  # The model's tables list every mesh edge exactly once per end.
  v, f, _ = sim.two_layer_cloth(5, 4, 0.02)
  m = sim.build_model(v, f)
  pairs = {(i, int(m.colour_nbr[c, i])) for c in range(m.colour_nbr.shape[0])
           for i in range(len(v)) if bool(m.colour_mask[c, i])}
  edges = {(int(a), int(b)) for a, b in sim.mesh_edges(f)}
  assert pairs == edges | {(b, a) for a, b in edges}


def test_coloured_sweep_matches_sequential_numpy_projection():
  from mfjax.sim.stretch import coloured_sweep
  rng = np.random.default_rng(4)
  v, f = sim.grid_cloth(5, 5, 0.02)
  m = sim.build_model(v, f)
  x = (v + rng.normal(0, 0.004, v.shape)).astype(np.float32)
  w = np.asarray(m.inv_mass).copy()
  w[[0, 7]] = 0.0                                   # two pinned vertices
  alpha = 1e-3
  nbr, rest, mask = (np.asarray(a) for a in (m.colour_nbr, m.colour_rest, m.colour_mask))
  lam0 = rng.uniform(0, 1e-3, rest.shape).astype(np.float32)
  for comp in (0.0, 2e4):     # compression as stiff as tension; soft (~ w, PBD-style)
    got, lam = jax.jit(coloured_sweep)(jnp.asarray(x.T), jnp.asarray(w), m.colour_nbr,
                                       m.colour_rest, m.colour_mask, alpha, jnp.asarray(lam0),
                                       comp)
    # Reference: project the edges one at a time, colour by colour (XPBD, Macklin 2016);
    # a compressed edge with its own compliance and no multiplier term.
    xr = x.astype(np.float64).copy()
    lr = lam0.astype(np.float64).copy()
    compressed = 0
    for c in range(nbr.shape[0]):
      done = set()
      for i in range(len(v)):
        j = int(nbr[c, i])
        if not mask[c, i] or (j, i) in done:
          continue
        done.add((i, j))
        d = xr[j] - xr[i]
        dist = np.linalg.norm(d)
        if w[i] + w[j] == 0:
          continue
        compressed += dist < rest[c, i]
        if dist < rest[c, i] and comp > 0:
          dl = (dist - rest[c, i]) / (w[i] + w[j] + alpha + comp)
        else:
          dl = (dist - rest[c, i] - alpha * lr[c, i]) / (w[i] + w[j] + alpha)
        lr[c, i] += dl
        lr[c, j] += dl
        xr[i] += w[i] * dl * d / dist
        xr[j] -= w[j] * dl * d / dist
    assert compressed > 10
    np.testing.assert_allclose(np.asarray(got).T, xr, atol=1e-6)
    np.testing.assert_allclose(np.asarray(lam), lr, rtol=1e-4, atol=1e-9)
  with pytest.raises(ValueError, match="stretch_solver"):
    sim.SimParams(stretch_solver="sor").validate()


def test_take_columns_equals_the_2d_gather_without_transposes():
  """`stretch.take_columns` is a[:, j] (checked against NumPy, alone and under vmap), and
  under jit(vmap) it compiles to gathers with no transpose (a[:, j] needs one per gather
  with XLA's default flags: its canonical gather writes [V, 3] rows; the reason the
  helper exists)."""
  from mfjax.sim.stretch import take_columns
  rng = np.random.default_rng(3)
  a = rng.normal(size=(4, 3, 50)).astype(np.float32)
  j = rng.integers(0, 50, size=(4, 6, 50)).astype(np.int32)
  want = np.stack([a[b][:, j[b]] for b in range(4)])          # [4, 3, 6, 50]
  np.testing.assert_array_equal(np.asarray(take_columns(jnp.asarray(a[0]), jnp.asarray(j[0, 2]))),
                                a[0][:, j[0, 2]])

  got = jax.jit(jax.vmap(lambda x, ids: jnp.stack(
      [take_columns(x, ids[k]) for k in range(ids.shape[0])], axis=1)))(a, j)
  np.testing.assert_array_equal(np.asarray(got), want)

  # The solver's pattern: gathered columns summed slot by slot.
  def flat(x, ids):
    return sum(take_columns(x, ids[k]) - x for k in range(ids.shape[0]))

  def plain(x, ids):
    return sum(x[:, ids[k]] - x for k in range(ids.shape[0]))

  np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(flat))(a, j)),
                             np.asarray(jax.jit(jax.vmap(plain))(a, j)), rtol=0, atol=0)
  hlo = jax.jit(jax.vmap(flat)).lower(a, j).compile().as_text()
  assert hlo.count(" gather(") >= 1
  # (Whether a[:, j]'s transposes stay separate ops depends on XLA's CPU flags, which the
  # suite's conftest changes; the flat gather has none either way.)
  assert hlo.count("transpose(") == 0
