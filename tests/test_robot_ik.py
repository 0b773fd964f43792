"""IK within joint bounds (the speed box of a path step), best-iterate, aimed starts and
waypoints under the table: against brute-force searches of the joint space and the
forward kinematics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import robot


@pytest.fixture(scope="module")
def arm():
    return robot.load_arm()


@pytest.fixture(scope="module")
def mount():
    return robot.Mount(pos=jnp.asarray([-0.6, 0.0, 0.0]), yaw=jnp.asarray(0.0))


@pytest.fixture(scope="module")
def boxed(arm, mount):
    """Speed-box solves from random tool-down-ish poses towards targets 10-25 cm away
    (more than one 0.1 s step of 180 deg/s allows for some), and a brute-force search of
    the same box (20 000 joint vectors each, then the best 200 refined by random
    shrinking perturbations)."""
    rng = np.random.default_rng(0)
    n = 12
    q0 = np.asarray(robot.HOME_Q, np.float32)[None] + rng.uniform(-0.4, 0.4, (n, 6)).astype(np.float32)
    q0[:, 0] = rng.uniform(-1.0, 1.0, n)
    fk = jax.jit(jax.vmap(lambda q: robot.fingertip(arm, mount, q)))
    tips = np.asarray(fk(jnp.asarray(q0)))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    targets = (tips + d * rng.uniform(0.1, 0.25, (n, 1))).astype(np.float32)
    dq = np.pi * 0.1
    solve = jax.jit(jax.vmap(lambda t, q: robot.solve_ik(arm, mount, t, q, iterations=12, orient_weight=0.0,
                                                         lower=q - dq, upper=q + dq)))
    res = jax.tree.map(np.asarray, solve(jnp.asarray(targets), jnp.asarray(q0)))
    lo, hi = np.asarray(arm.q_lower), np.asarray(arm.q_upper)
    brute = []
    for i in range(n):
        blo, bhi = np.maximum(lo, q0[i] - dq), np.minimum(hi, q0[i] + dq)
        qs = rng.uniform(blo, bhi, (20000, 6)).astype(np.float32)
        r = np.linalg.norm(np.asarray(fk(jnp.asarray(qs))) - targets[i], axis=1)
        best = qs[np.argsort(r)[:200]]
        for scale in (0.05, 0.02, 0.005):
            cand = np.clip(best[:, None] + rng.normal(0, scale, (200, 20, 6)), blo, bhi).reshape(-1, 6)
            cand = np.concatenate([best, cand.astype(np.float32)])
            rc = np.linalg.norm(np.asarray(fk(jnp.asarray(cand))) - targets[i], axis=1)
            best = cand[np.argsort(rc)[:200]]
        brute.append(float(np.linalg.norm(np.asarray(fk(jnp.asarray(best[:1])))[0] - targets[i])))
    start_res = np.linalg.norm(tips - targets, axis=1)
    return q0, targets, res, np.asarray(brute), start_res, dq


def test_speed_box_is_respected(arm, boxed):
    q0, _, res, _, _, dq = boxed
    assert (np.abs(res.q - q0) <= dq + 1e-5).all()
    assert ((res.q >= np.asarray(arm.q_lower) - 1e-6) & (res.q <= np.asarray(arm.q_upper) + 1e-6)).all()


def test_speed_box_solve_matches_brute_force(boxed):
    # The boxed solve gets as near the target as a brute-force search of the same box
    # (within 5 mm; it may do better: the search is random), never further than its start.
    _, _, res, brute, start_res, _ = boxed
    assert (res.residual <= brute + 5e-3).all(), (res.residual, brute)
    assert (res.residual <= start_res + 1e-6).all()
    # Some targets are out of the box's reach (the test is not trivial), some within it.
    assert (brute > 0.01).any() and (brute < 2e-3).any()


def test_solve_never_ends_further_than_its_start(arm, mount):
    # Random starts anywhere in the limits towards random table-box targets, a path
    # step's 12 iterations: without the best iterate a damped step can diverge near a
    # singularity (5 of these 256 solves ended up to 0.30 m further than they started).
    rng = np.random.default_rng(1)
    n = 256
    lo, hi = np.asarray(arm.q_lower), np.asarray(arm.q_upper)
    q0 = rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (n, 6)).astype(np.float32)
    targets = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.6], (n, 3)).astype(np.float32)
    fk = jax.jit(jax.vmap(lambda q: robot.fingertip(arm, mount, q)))
    start = np.linalg.norm(np.asarray(fk(jnp.asarray(q0))) - targets, axis=1)
    solve = jax.jit(jax.vmap(lambda t, q: robot.solve_ik(arm, mount, t, q, iterations=12, orient_weight=0.0)))
    res = jax.tree.map(np.asarray, solve(jnp.asarray(targets), jnp.asarray(q0)))
    assert (res.residual <= start + 1e-4).all()  # (the last iterate unless 0.1 mm worse)
    np.testing.assert_allclose(np.asarray(fk(jnp.asarray(res.q))), res.position, atol=1e-6)


def test_aimed_starts_reach_what_a_brute_force_multistart_reaches(arm, mount):
    # Grasp points on the table near the base and far from it (a cuff can lie 0.15 m from
    # a base axis, the other side's hem corner 0.9 m away): `reach_start` (6 starts,
    # 60 iterations) against 24 starts x 200 iterations.
    rng = np.random.default_rng(2)
    n = 64
    r = rng.uniform(0.12, 1.05, n)
    a = rng.uniform(-1.5, 1.5, n)
    pts = np.stack([-0.6 + r * np.cos(a), r * np.sin(a), np.full(n, 0.004)], -1).astype(np.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    ok = lambda res: np.asarray(res.reachable & ~res.collides)
    fast = jax.jit(jax.vmap(lambda p, k: robot.reach_start(arm, mount, p, k)))
    slow = jax.jit(jax.vmap(lambda p, k: robot.solve_ik_multistart(arm, mount, p, k, 24, iterations=200,
                                                                   tol=2e-3)))
    f, s = ok(fast(jnp.asarray(pts), keys)), ok(slow(jnp.asarray(pts), keys))
    assert s.sum() >= 32 and (~s).sum() >= 3  # both kinds occur
    assert (f <= s).all()  # never reports more than exists
    assert f[s].mean() >= 0.97, (r[s & ~f])
    # Aimed at the target, the first start alone reaches the near points.
    near = (r < 0.3) & s
    aim = jax.jit(jax.vmap(lambda p: robot.solve_ik(arm, mount, p, robot.aimed_starts(arm, mount, p)[0],
                                                    iterations=60, tol=2e-3)))
    assert ok(aim(jnp.asarray(pts[near]))).mean() >= 0.5


def test_waypoints_under_the_table_are_aimed_above_it(arm, mount):
    # A path that dips 8 cm under the table: flagged unreachable there, the fingertip
    # stays at the table top or above, and follows the path's x, y.
    k = 10
    t = np.linspace(0, 1, k)[:, None]
    way = np.array([-0.25, -0.1, 0.05]) + t * np.array([0.0, 0.2, 0.0])
    way[:, 2] -= 0.13 * np.sin(np.pi * t[:, 0])
    way = jnp.asarray(way.astype(np.float32))
    q0 = robot.reach_start(arm, mount, way[0], jax.random.PRNGKey(0)).q
    path = jax.tree.map(np.asarray, jax.jit(lambda w, q: robot.plan_joint_path(
        arm, mount, w, q, 0.1))(way, q0))
    below = np.asarray(way[:, 2]) < 0
    assert below.any() and (~below).any()
    np.testing.assert_array_equal(path.reachable, ~below)
    assert (path.positions[:, 2] >= -2e-3).all()
    np.testing.assert_allclose(path.positions[:, :2], np.asarray(way[:, :2]), atol=3e-3)
    np.testing.assert_allclose(path.error, np.maximum(0.0, -np.asarray(way[:, 2])), atol=3e-3)
