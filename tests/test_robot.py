"""xArm6 model, IK, joint paths, capsules: against the published DH table, mjx.kinematics,
brute-force NumPy geometry and the joint/speed limits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax import robot

# Optimised code for this file's long MJX servo rollout: the suite compiles at LLVM -O0
# (tests/conftest.py), under which these 300 steps run 10x slower.
_RUN_FAST = {"xla_backend_optimization_level": 2}

TOL_FK = 1e-3  # m


@pytest.fixture(scope="module")
def arm():
    return robot.load_arm()


@pytest.fixture(scope="module")
def mount():
    return robot.mount_at(robot.default_mounts(), 0)


def _random_q(arm, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(arm.q_lower), np.asarray(arm.q_upper)
    return rng.uniform(lo, hi, size=(n, 6)).astype(np.float32)


def test_limits_are_the_published_ones(arm):
    np.testing.assert_allclose(np.degrees(arm.q_lower), robot.XARM6_LIMITS_DEG[:, 0], atol=1e-3)
    np.testing.assert_allclose(np.degrees(arm.q_upper), robot.XARM6_LIMITS_DEG[:, 1], atol=1e-3)
    np.testing.assert_allclose(arm.qd_max, np.pi)


def test_zero_pose_is_the_published_one(arm):
    # uFactory: at zero joint angles the flange is at (207, 0, 112) mm, pointing down.
    p, r = jax.jit(lambda q: robot.flange_pose(arm, q))(jnp.zeros(6))
    np.testing.assert_allclose(p, [0.207, 0.0, 0.112], atol=1e-5)
    np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-5)


@pytest.fixture(scope="module")
def fk_batch(arm, mount):
    """One compiled call: frames, flange pose, fingertip (base and mounted) at random q."""
    qs = _random_q(arm, 64, 0)
    origin = robot.Mount(jnp.zeros(3), jnp.zeros(()))

    def one(q):
        return (robot.frames(arm, q), robot.flange_pose(arm, q), robot.fingertip(arm, origin, q),
                robot.fingertip(arm, mount, q))

    return qs, jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(jnp.asarray(qs)))


def test_fk_matches_published_dh(fk_batch):
    qs, (_, (pos, rot), tip, _) = fk_batch
    for q, p, r, t in zip(qs, pos, rot, tip):
        ref = robot.dh_forward(q)
        assert np.linalg.norm(p - ref[:3, 3]) < TOL_FK
        np.testing.assert_allclose(r, ref[:3, :3], atol=1e-4)
        # The fingertip is 0.172 m along the flange's z axis.
        assert np.linalg.norm(t - (ref[:3, 3] + 0.172 * ref[:3, 2])) < TOL_FK


def test_chain_fk_matches_mujoco_c(arm, fk_batch):
    # The same model in the MuJoCo C engine (mjx.kinematics matches it: MJX's own tests).
    import mujoco

    qs, (ours, *_) = fk_batch
    m = arm.mj_model
    d = mujoco.MjData(m)
    for i, q in enumerate(qs[:8]):
        d.qpos[:] = 0.0
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(ours.site_pos[i], d.site_xpos, atol=1e-5)
        np.testing.assert_allclose(ours.geom_pos[i], d.geom_xpos, atol=1e-5)
        np.testing.assert_allclose(ours.geom_rot[i].reshape(-1, 9), d.geom_xmat, atol=1e-5)
        np.testing.assert_allclose(ours.body_pos[i], d.xpos, atol=1e-5)


def test_mount_places_the_base(fk_batch, mount):
    _, (_, _, base, tip) = fk_batch
    c, s = np.cos(float(mount.yaw)), np.sin(float(mount.yaw))
    expect = base @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + np.asarray(mount.pos)
    np.testing.assert_allclose(tip, expect, atol=1e-5)


# Beyond the arm's reach (> 1.1 m from the shoulder) and under the table.
FAR = np.array([[0.7, 0.0, 0.1], [0.3, 0.9, 0.0], [-0.6, 0.0, 1.4], [-0.2, 0.0, -0.3]], np.float32)


@pytest.fixture(scope="module")
def ik_results(arm, mount):
    # Targets the arm can reach by construction: FK of random in-limit joint angles whose
    # links clear the table, inside the table's workspace box; then FAR.
    qs = jnp.asarray(_random_q(arm, 400, 2))
    tip = np.asarray(jax.jit(jax.vmap(lambda q: robot.fingertip(arm, mount, q)))(qs))
    clear = np.asarray(jax.jit(jax.vmap(lambda q: robot.table_clearance(arm, mount, q)))(qs))
    keep = (clear > 0.01) & (tip[:, 2] > 0.0) & (tip[:, 2] < 0.4) & (np.abs(tip[:, 1]) < 0.5) \
        & (tip[:, 0] < 0.2)
    assert keep.sum() >= 28
    targets = np.concatenate([tip[keep][:28], FAR])
    fn = jax.jit(jax.vmap(lambda t, k: robot.solve_ik_multistart(arm, mount, t, k, 4, iterations=60)))
    res = fn(jnp.asarray(targets), jax.random.split(jax.random.PRNGKey(0), targets.shape[0]))
    return targets, jax.tree.map(np.asarray, res)


def test_ik_reaches_reachable_targets(arm, mount, ik_results):
    targets, res = ik_results
    r = res.residual[:28]
    assert np.mean(r < 2e-3) >= 0.95, r
    # The reported position is the forward kinematics of the returned q.
    fk = np.asarray(jax.jit(jax.vmap(lambda q: robot.fingertip(arm, mount, q)))(jnp.asarray(res.q)))
    np.testing.assert_allclose(fk, res.position, atol=1e-6)
    np.testing.assert_array_equal(res.reachable, res.residual < 1e-3)


def test_ik_reports_unreachable_and_keeps_limits(arm, ik_results):
    _, res = ik_results
    bad = ~res.reachable[28:] | res.collides[28:]
    assert bad.all()
    assert (res.residual[28:31] > 0.05).all()
    assert res.collides[31] or not res.reachable[31]
    lo, hi = np.asarray(arm.q_lower), np.asarray(arm.q_upper)
    assert ((res.q >= lo - 1e-6) & (res.q <= hi + 1e-6)).all()


@pytest.fixture(scope="module")
def planned(arm):
    mounts = robot.default_mounts()
    start = jnp.asarray([[-0.3, 0.1, 0.0], [0.3, 0.1, 0.0]], jnp.float32)
    k = 20
    t = np.linspace(0, 1, k + 1)[1:, None]
    # Arm 0: a lift-and-fold arc to the middle; arm 1: out of reach across the table.
    arc0 = np.asarray(start[0]) + t * np.array([0.25, 0.0, 0.0]) + np.sin(np.pi * t) * np.array([0, 0, 0.15])
    far1 = np.asarray(start[1]) + t * np.array([-1.4, 0.0, 0.0])
    way = jnp.asarray(np.stack([arc0, far1]).astype(np.float32))
    keys = jax.random.PRNGKey(3)

    @jax.jit
    def run(way):
        perm, st, ok = robot.assign_arms(arm, mounts, start, jnp.array([True, True]), keys)
        pos, paths, q_end = robot.execute_waypoints(arm, mounts, way, st.q, jnp.array([True, True]),
                                                    dt=1.0 / 15.0)
        return perm, st, ok, pos, paths, q_end

    return mounts, start, way, run(way)


def test_assign_arms_and_path(arm, planned):
    mounts, start, way, (perm, st, ok, pos, paths, q_end) = planned
    np.testing.assert_array_equal(perm, [0, 1])  # left contact to the left arm
    assert np.asarray(ok).all()
    np.testing.assert_allclose(st.position, start, atol=2e-3)
    err = np.asarray(paths.error)
    assert err[0].max() < 2e-3 and np.asarray(paths.reachable[0]).all()
    # Arm 1 cannot follow: flagged, and its executed positions stay where an arm can be.
    assert not np.asarray(paths.reachable[1]).all() and err[1].max() > 0.3
    fk = np.asarray(jax.vmap(jax.vmap(lambda m, q: robot.fingertip(arm, m, q), in_axes=(None, 0)))(
        mounts, paths.q))
    np.testing.assert_allclose(fk, pos, atol=1e-5)
    np.testing.assert_array_equal(q_end, paths.q[:, -1])


def test_path_respects_joint_speed_and_limits(arm, planned):
    _, _, _, (perm, st, ok, pos, paths, q_end) = planned
    q = np.concatenate([np.asarray(st.q)[:, None], np.asarray(paths.q)], axis=1)
    step = np.abs(np.diff(q, axis=1))
    assert (step <= np.pi / 15.0 + 1e-5).all()
    assert ((q >= np.asarray(arm.q_lower) - 1e-6) & (q <= np.asarray(arm.q_upper) + 1e-6)).all()


def test_capsules_follow_links(arm, mount):
    q = jnp.asarray(_random_q(arm, 1, 5)[0])
    p0, p1, r, f = jax.jit(lambda q: (*robot.capsules(arm, mount, q), robot.frames(arm, q)))(q)
    to_table = lambda p: np.asarray(mount.to_table(p))
    body = {arm.mj_model.body(i).name: i for i in range(arm.mj_model.nbody)}
    # link2 runs from the shoulder (link2 origin) to the elbow (link3 origin).
    i = robot.arm.CLOTH_GEOMS.index("link2")
    ends = {tuple(np.round(to_table(f.body_pos[body["link2"]]), 5)), tuple(np.round(to_table(f.body_pos[body["link3"]]), 5))}
    got = {tuple(np.round(np.asarray(p0[i]), 5)), tuple(np.round(np.asarray(p1[i]), 5))}
    assert ends == got
    np.testing.assert_allclose(r[i], 0.05)


def _brute_push(x, p0, p1, r, movable):
    x = x.copy()
    for a, b, rr in zip(p0, p1, r):
        ab = b - a
        t = np.clip(((x - a) @ ab) / (ab @ ab), 0, 1)
        c = a + t[:, None] * ab
        d = np.linalg.norm(x - c, axis=1)
        inside = (d < rr) & movable
        x[inside] = c[inside] + (x[inside] - c[inside]) / d[inside, None] * rr
    return x


def test_push_out_of_capsules_vs_numpy():
    rng = np.random.default_rng(7)
    p0 = np.array([[0.0, 0.0, 0.1], [0.5, 0.5, 0.2]], np.float32)
    p1 = np.array([[0.3, 0.0, 0.1], [0.5, 0.5, 0.5]], np.float32)
    r = np.array([0.05, 0.08], np.float32)
    x = np.concatenate([rng.uniform([-0.1, -0.1, 0.0], [0.4, 0.1, 0.2], (300, 3)),
                        rng.uniform([0.4, 0.4, 0.1], [0.6, 0.6, 0.6], (300, 3))]).astype(np.float32)
    movable = rng.random(600) > 0.2
    out = np.asarray(robot.push_out_of_capsules(jnp.asarray(x), jnp.asarray(p0), jnp.asarray(p1),
                                                jnp.asarray(r), jnp.asarray(movable)))
    ref = _brute_push(x.astype(np.float64), p0, p1, r, movable)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    assert ((out == x).all(axis=1) | movable).all()  # held vertices stay
    for a, b, rr in zip(p0, p1, r):
        ab = b - a
        t = np.clip(((out - a) @ ab) / (ab @ ab), 0, 1)
        d = np.linalg.norm(out - (a + t[:, None] * ab), axis=1)
        assert (d[movable] >= rr - 1e-5).all()
    assert (~np.all(out == x, axis=1)).sum() > 50  # the test moved many points


def test_mjx_servo_tracks_plan(arm, mount):
    q0 = jnp.asarray(robot.HOME_Q, jnp.float32)
    ramp = jnp.minimum(jnp.linspace(0.0, 2.0, 12), 1.0)  # 6 waypoints of ramp, then hold
    q_path = q0 + ramp[:, None] * jnp.asarray([0.3, 0.2, -0.2, 0.0, 0.2, 0.0])
    d0 = robot.init_data(arm, q0)
    run = jax.jit(lambda d, qp: robot.track_joint_path(arm, mount, d, qp, 25),
                  compiler_options=_RUN_FAST)
    d, q, tip = run(d0, q_path)
    # 25 steps of 2 ms per waypoint. A PD servo lags a ramp of speed v by about
    # (kv + damping) / kp * v = 110 / 2000 * 1.1 rad/s = 0.06 rad, then settles.
    err = np.abs(np.asarray(q) - np.asarray(q_path))
    assert err[:6].max() < 0.09, err
    assert err[-1].max() < 3e-3, err
    fk = np.asarray(jax.vmap(lambda qq: robot.fingertip(arm, mount, qq))(q))
    np.testing.assert_allclose(fk, tip, atol=1e-4)
    assert np.all(np.isfinite(np.asarray(d.qvel)))


def test_capsule_mesh():
    p0 = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3]])
    p1 = np.array([[0.0, 0.0, 0.5], [0.4, 0.2, 0.3]])
    r = np.array([0.05, 0.02])
    v, f = robot.capsule_mesh(p0, p1, r, segments=8)
    assert v.shape == (32, 3) and f.shape == (2 * 4 * 7, 3) and f.max() == 31
    for k in range(2):
        ring = v[16 * k:16 * (k + 1)]
        ab = p1[k] - p0[k]
        t = (ring - p0[k]) @ ab / (ab @ ab)
        d = np.linalg.norm(ring - (p0[k] + t[:, None] * ab), axis=1)
        np.testing.assert_allclose(d, r[k], atol=1e-6)
        np.testing.assert_allclose(np.sort(t), np.r_[np.zeros(8), np.ones(8)], atol=1e-6)
    # Each capsule's faces use its own vertices only, and every vertex is used.
    assert set(np.unique(f[: len(f) // 2])) == set(range(16))
    vj, fj = robot.capsule_mesh(jnp.asarray(p0, jnp.float32), jnp.asarray(p1, jnp.float32),
                                jnp.asarray(r, jnp.float32), segments=8)
    np.testing.assert_allclose(vj, v, atol=1e-6)
    np.testing.assert_array_equal(fj, f)


def test_outline_mounts_clear_the_garment_and_reach_both_sides(arm):
    # The side folds grasp a cuff and the hem corner of one side with two grippers, so
    # both arms must reach both; the bases stand beside the torso, below the sleeves.
    from mfjax.garments import sample_garments

    g = sample_garments(1234, "short-sleeve", 1, resolution=300)[0]
    v = np.asarray(g.vertices)
    mounts = robot.outline_mounts([v], y_fraction=0.45, clearance=0.12)
    pos = np.asarray(mounts.pos)[0]
    assert pos[0, 0] < 0 < pos[1, 0] and np.allclose(pos[:, 2], 0.0)
    np.testing.assert_allclose(pos[:, 1], v[:, 1].min() + 0.45 * np.ptp(v[:, 1]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(mounts.yaw)[0], [0.0, np.pi])
    for a in range(2):  # as near as the clearance allows (brute force over the vertices)
        side = v[np.sign(v[:, 0]) == np.sign(pos[a, 0])]
        d = np.linalg.norm(side[:, :2] - pos[a, :2], axis=1)
        assert abs(d.min() - 0.12) < 1e-5
    assert np.abs(pos[:, 0]).max() < np.abs(v[:, 0]).max()  # nearer than the cuffs
    lo = v[v[:, 1] < v[:, 1].min() + 0.02]
    targets = np.stack([v[np.argmin(v[:, 0])], v[np.argmax(v[:, 0])],       # cuffs
                        lo[np.argmin(lo[:, 0])], lo[np.argmax(lo[:, 0])]])  # hem corners
    reach = jax.jit(lambda m, p: robot.reachability(arm, m, p, jax.random.PRNGKey(0)))
    m0 = jax.tree.map(lambda a: a[0], mounts)
    assert np.asarray(reach(m0, jnp.asarray(targets))).all()
    # Beside the garment's widest point on its middle line, the far hem corner is out of reach.
    old = robot.garment_mounts(np.float32(np.abs(v[:, 0]).max()))
    ok_old = np.asarray(reach(old, jnp.asarray(targets)))
    assert not ok_old[0, 3] and not ok_old[1, 2]
