"""Arm-cloth coupling: a falling sheet drapes over a capsule instead of passing through it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import robot, sim

CAP_Z, CAP_R, MARGIN = 0.08, 0.03, 0.004


@pytest.fixture(scope="module")
def dropped():
    v, f = sim.grid_cloth(10, 10, 0.03, z=0.15)
    model = sim.build_model(np.asarray(v), np.asarray(f), sim.SimParams())
    p0 = jnp.asarray([[-0.3, 0.0, CAP_Z]], jnp.float32)
    p1 = jnp.asarray([[0.3, 0.0, CAP_Z]], jnp.float32)
    ctrl = sim.Control(gripper_pos=jnp.zeros((24, 2, 3)), gripper_on=jnp.zeros((24, 2), bool))

    @jax.jit
    def run(radius):
        caps = (p0, p1, radius)

        def one(s, c):
            return robot.step_with_capsules(model, s, c, caps, caps, splits=5, self_collision=False,
                                            margin=MARGIN), None
        return jax.lax.scan(one, sim.init(model), ctrl)[0]

    with_cap = run(jnp.asarray([CAP_R], jnp.float32))
    without = run(jnp.asarray([0.0], jnp.float32))
    return np.asarray(v), np.asarray(with_cap.positions), np.asarray(without.positions), with_cap


def test_cloth_drapes_over_capsule(dropped):
    v, x, x_free, state = dropped
    d = np.sqrt(x[:, 1] ** 2 + (x[:, 2] - CAP_Z) ** 2)  # distance to the capsule axis (along x)
    assert d.min() >= CAP_R + MARGIN - 1e-4
    centre = np.abs(v[:, 1]) < 0.02
    np.testing.assert_allclose(x[centre, 2], CAP_Z + CAP_R + MARGIN, atol=0.006)
    assert x[:, 2].min() < CAP_Z  # the sides hang down
    assert np.isfinite(np.asarray(state.velocities)).all()
    # Without the capsule the same sheet falls (much) lower.
    assert x_free[centre, 2].max() < CAP_Z - 0.02


def test_split_model_validates():
    v, f = sim.grid_cloth(3, 3, 0.03)
    model = sim.build_model(np.asarray(v), np.asarray(f), sim.SimParams())
    sub = robot.split_model(model, 5)
    assert sub.params.substeps * 5 == model.params.substeps
    np.testing.assert_allclose(float(sub.params.dt) * 5, float(model.params.dt), rtol=1e-6)
    with pytest.raises(ValueError, match="must divide"):
        robot.split_model(model, 4)


def test_arm_capsules_flatten_per_arm():
    arm = robot.load_arm()
    mounts = robot.default_mounts()
    q = jnp.stack([arm.home, arm.home + 0.1])
    (p0, p1, r), (a0, a1, ra) = jax.jit(lambda q: (
        robot.arm_capsules(arm, mounts, q), robot.capsules(arm, robot.mount_at(mounts, 1), q[1])))(q)
    n = len(arm.cloth_geoms)
    np.testing.assert_allclose(p0[n:], a0, atol=1e-6)
    np.testing.assert_allclose(p1[n:], a1, atol=1e-6)
    np.testing.assert_allclose(r[n:], ra)


def test_interpolate_joint_path():
    q0 = jnp.zeros((2, 6))
    qf = jnp.stack([jnp.ones((3, 6)) * jnp.arange(1, 4)[:, None], -jnp.ones((3, 6))])
    q = np.asarray(robot.interpolate_joint_path(q0, qf, 4))
    assert q.shape == (12, 2, 6)
    np.testing.assert_allclose(q[3::4, 0, 0], [1, 2, 3])  # frame ends hit the waypoints
    np.testing.assert_allclose(q[:4, 0, 0], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(q[:, 1, 0], np.r_[[-0.25, -0.5, -0.75], -np.ones(9)])
