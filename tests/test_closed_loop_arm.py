"""The closed loop with the xArm6 arms (`robot="arm"`) and the camera (`observe="camera"`),
small random-weight models: the grippers sit at the arms' fingertips (forward kinematics
here), joint and speed limits hold, the cloth stays out of the link capsules (NumPy
segment distances), unreachable grasps and waypoints are flagged and not executed, the
batch does not mix garments, and the camera's points lie on the garment's visible side."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from loop_models import N, garments, moving_planner, stages  # noqa: F401 (module fixtures)
from mfjax import robot, sim
from mfjax.control import episode
from mfjax.control.closed_loop import LoopConfig

# "no_contact" picks among the most-moving points: valid grasps without a trained model.
# One compiled loop for every test: the arms, observing through the camera, with a second
# grasp round (the moving planner's check plan always passes the 1 cm regrasp motion).
ARM = LoopConfig(replan_frames=3, max_replans=2, settle_frames=2, steps_per_frame=2,
                 num_samples=16, mode="no_contact", robot="arm", observe="camera",
                 regrasps=1, regrasp_motion=0.01)
FRAME_DT = ARM.steps_per_frame / 60.0


@pytest.fixture(scope="module")
def planner():
    return moving_planner(advance=0.5, lift=0.25)


@pytest.fixture(scope="module")
def arm_run(planner, garments, stages):
    return episode.run_closed_loop(planner, garments, stages, seed=0, config=ARM)


def _init_batch(model):
    from mfjax.folding.program import SEPARATE_ITERATIONS
    return sim.init(model, separate_iterations=SEPARATE_ITERATIONS)


_init_batch = jax.jit(jax.vmap(_init_batch))  # one compilation for the tests below


def _initial(garments):
    """(model, state) of the garments as `episode.run_closed_loop` starts them."""
    model, _ = sim.build_batch(list(garments), sim.SimParams())
    return model, _init_batch(model)


def _tips(arm, mounts_b, q):
    """Fingertips [T, 2, 3] of q [T, 2, 6] for one garment's mounts (pos [2, 3])."""
    m = robot.Mount(pos=jnp.asarray(mounts_b.pos), yaw=jnp.asarray(mounts_b.yaw))
    return np.asarray(jax.vmap(lambda qq: jax.vmap(lambda mm, q1: robot.fingertip(arm, mm, q1))(
        m, qq))(jnp.asarray(q)))


def test_arm_run_grasps_and_is_finite(arm_run, garments):
    tr = arm_run["trace"]
    per_stage = 2 * (ARM.max_replans * ARM.replan_frames + ARM.settle_frames)  # two rounds
    assert ARM.frames_per_stage == per_stage
    assert arm_run["frames"].shape[:2] == (len(garments), per_stage)
    assert tr.arm.q.shape == (len(garments), per_stage, 2, 6)
    np.testing.assert_array_equal(tr.rounds_used, 2)
    # Both rounds grasp anew (fresh contacts at each round's first plan), the arms retreat
    # between them (grippers open at the end of the first round's settle).
    r = ARM.max_replans
    assert tr.contact_valid[:, 0, 0].any(axis=-1).all() and tr.contact_valid[:, 0, r].any(axis=-1).all()
    assert not tr.arm.gripper_on[:, per_stage // 2 - 1].any()
    assert tr.arm.gripper_on[:, per_stage // 2:].any(axis=(1, 2)).all()
    for b, g in enumerate(garments):
        assert np.all(np.isfinite(arm_run["frames"][b, :, : g.num_vertices]))
        assert not int(arm_run["error_bits"][b]) & sim.NONFINITE
    # The default mounts reach a T-shirt's hem: both arms grasp, and the cloth moves.
    assert tr.arm.grasp_ok.all() and tr.arm.gripper_on.any(axis=1).all()
    assert not tr.arm.grasp_skipped.any()
    # Left contact to the left arm (arm 0 stands at -x).
    c = tr.contacts[:, 0, 0]
    assert np.all(c[:, 0, 0] <= c[:, 1, 0])


def test_grippers_are_at_the_fingertips(arm_run, garments):
    arm = episode.default_arm()
    tr = arm_run["trace"].arm
    for b in range(len(garments)):
        mounts = jax.tree.map(lambda a: a[b], arm_run["mounts"])
        tips = _tips(arm, mounts, tr.q[b])
        on = tr.gripper_on[b]
        gap = np.linalg.norm(tips - tr.gripper_pos[b], axis=-1)
        assert on.any()
        assert gap[on].max() < 1e-4, gap[on].max()
        # The first frame's gripper is within one frame's reach of the chosen contact.
        contact = arm_run["trace"].contacts[b, 0, 0]
        first = np.argmax(on, axis=0)
        for g in range(2):
            assert np.linalg.norm(tr.gripper_pos[b, first[g], g] - contact[g]) < 0.1


def test_joint_and_speed_limits(arm_run):
    arm = episode.default_arm()
    q = arm_run["trace"].arm.q
    assert (q >= np.asarray(arm.q_lower) - 1e-5).all() and (q <= np.asarray(arm.q_upper) + 1e-5).all()
    # Within each grasp round (the approach to a round's or a stage's first grasp is not
    # simulated: `robot.retreat`).
    for part in np.split(q, 2, axis=1):
        step = np.abs(np.diff(part, axis=1))
        assert step.max() <= np.pi * FRAME_DT * (1 + 1e-4) + 1e-6, step.max()


def test_cloth_stays_out_of_the_links(arm_run, garments):
    arm = episode.default_arm()
    tr = arm_run["trace"].arm
    for b, g in enumerate(garments):
        mounts = jax.tree.map(lambda a: a[b], arm_run["mounts"])
        m = robot.Mount(pos=jnp.asarray(mounts.pos), yaw=jnp.asarray(mounts.yaw))
        p0, p1, r = (np.asarray(a) for a in robot.arm_capsules(arm, m, jnp.asarray(tr.q[b, -1])))
        x = arm_run["final"][b, : g.num_vertices]
        ab = p1 - p0
        t = np.clip(np.einsum("vld,ld->vl", x[:, None] - p0[None], ab) / np.sum(ab * ab, -1), 0, 1)
        d = np.linalg.norm(x[:, None] - (p0[None] + t[..., None] * ab[None]), axis=-1)
        assert (d - r[None]).min() > 0.004 - 1e-3, (d - r[None]).min()


def test_batch_does_not_mix_garments(planner, garments, stages, arm_run):
    # The same compiled batch with the garments swapped (keys and mounts follow them).
    model, state = _initial(garments[::-1])
    ids = np.stack([episode.observation_ids(g.num_vertices, N, i) for i, g in enumerate(garments)])[::-1]
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(0), i) for i in range(2)])[::-1]
    config, mounts, q_park, camera = episode.hardware_inputs(garments[::-1], ARM)
    fn = episode._hardware_loop_fn((2,), config)
    final, trace = fn(planner, model, state, jnp.asarray(ids), jnp.asarray(stages.embeddings),
                      jnp.asarray([True]), keys, jnp.zeros(1), jnp.zeros(1, bool),
                      jnp.asarray([ARM.regrasp_motion, ARM.regrasp_length], jnp.float32),
                      mounts, q_park,
                      camera)
    for b, g in enumerate(garments):
        v = g.num_vertices
        np.testing.assert_allclose(np.asarray(final.positions)[1 - b, :v], arm_run["final"][b, :v],
                                   atol=2e-4)
        np.testing.assert_allclose(np.asarray(trace.arm.q)[1 - b], arm_run["trace"].arm.q[b], atol=1e-4)


def test_unreachable_grasp_is_skipped(planner, garments, stages, arm_run):
    # Arm 1 stands 2 m away: its contact is flagged and never grasped; arm 0 still folds.
    mounts = robot.garment_mounts(np.array([0.4, 0.4], np.float32))
    mounts = mounts.replace(pos=mounts.pos.at[:, 1, 0].set(2.0))
    out = episode.run_closed_loop(planner, garments, stages, seed=0, config=ARM, mounts=mounts)
    tr = out["trace"].arm
    assert not tr.grasp_ok[:, 0, 1].any()
    assert tr.grasp_skipped[:, 0, 1].all()  # both contacts were valid (arm_run grasps both)
    assert not tr.gripper_on[..., 1].any()
    assert tr.grasp_ok[:, 0, 0].all() and tr.gripper_on[..., 0].any(axis=1).all()
    assert not out["trace"].contact_valid[:, 0, 0, 1].any()


def test_unreachable_waypoint_is_flagged_not_teleported(planner, garments, stages, arm_run):
    # Arm 0 stands 0.85 m behind its contact (-y), at the edge of its reach; the fold
    # takes the cloth away from it and up: the waypoints it cannot reach are counted, and
    # the gripper (with its cloth) stays where the arm's fingertip is.
    arm = episode.default_arm()
    c0 = arm_run["trace"].contacts[:, 0, 0, 0]  # [B, 3]
    mounts = robot.garment_mounts(np.array([0.4, 0.4], np.float32))
    base = np.stack([c0[:, 0], c0[:, 1] - 0.85, 0 * c0[:, 0]], -1)
    mounts = mounts.replace(pos=mounts.pos.at[:, 0].set(base))
    out = episode.run_closed_loop(planner, garments, stages, seed=0, config=ARM, mounts=mounts)
    tr = out["trace"].arm
    assert tr.grasp_ok[:, 0, 0].all()
    # (Lifting the cloth towards the shoulder's height lengthens the reach: not every
    # garment's path leaves it.)
    assert tr.unreachable[:, 0].sum() > 0
    assert (tr.max_error[tr.unreachable > 0] > 2e-3).all()
    for b in range(len(garments)):
        m = jax.tree.map(lambda a: a[b], out["mounts"])
        tips = _tips(arm, m, tr.q[b])
        on = tr.gripper_on[b, :, 0]
        np.testing.assert_allclose(tr.gripper_pos[b, on, 0], tips[on, 0], atol=1e-4)
        # Never beyond the arm's length from its shoulder (a2 + |(a3, d4)| + |(a5, d6 + TCP)|).
        shoulder = base[b] + np.array([0.0, 0.0, 0.267])
        length = 0.28949 + np.hypot(0.0775, 0.3425) + np.hypot(0.076, 0.097 + 0.172)
        assert np.linalg.norm(tips[on, 0] - shoulder, axis=-1).max() < length


def test_camera_loop_sees_the_top_surface(arm_run, garments):
    cam = arm_run["trace"].camera
    assert cam.points.shape == (len(garments), 1, 2 * ARM.max_replans, N, 3)  # two rounds
    assert not cam.overflow.any() and (cam.count > 1000).all()
    _, state = _initial(garments)
    for b, g in enumerate(garments):
        # The first observation: the initial (layer-separated) flat garment from above.
        x0 = np.asarray(state.positions[b, : g.num_vertices])
        layer = np.asarray(g.layer)
        z_front, z_back = x0[layer == 1, 2].mean(), x0[layer == 0, 2].mean()
        assert z_front > z_back + 0.005
        pts = cam.points[b, 0, 0]
        lo, hi = x0[:, :2].min(0) - 0.01, x0[:, :2].max(0) + 0.01
        assert ((pts[:, :2] >= lo) & (pts[:, :2] <= hi)).all()
        assert abs(np.median(pts[:, 2]) - z_front) < 0.003  # the front layer (noise ~2 mm)
        assert np.mean(pts[:, 2] > 0.5 * (z_front + z_back)) > 0.75  # (seams slope down)
        # Contacts are observed camera points (no vertex ids), in every plan.
        c = arm_run["trace"].contacts[b, 0]
        val = arm_run["trace"].contact_valid[b, 0]
        assert val[0].all()
        for r in range(ARM.max_replans):
            for gi in np.nonzero(val[r])[0]:
                assert np.min(np.linalg.norm(cam.points[b, 0, r] - c[r, gi], axis=-1)) < 1e-6


def test_camera_does_not_see_through_the_arms(arm_run, garments):
    # A later plan observes while the arms hold the cloth: no observed point lies behind
    # a link, palm or finger (the camera's line of sight), though the garment does.
    arm = episode.default_arm()
    cam = episode.hardware_inputs(garments, ARM)[3]
    c = np.asarray(cam.cam_to_table[:3, 3])
    tr = arm_run["trace"]
    hidden_any = 0
    for b, g in enumerate(garments):
        m = jax.tree.map(lambda a: jnp.asarray(a[b]), arm_run["mounts"])
        for r in range(1, ARM.max_replans):
            q = jnp.asarray(tr.arm.q[b, r * ARM.replan_frames - 1])  # the arms when it looked
            p0, p1, rad = (np.asarray(a).reshape((-1,) + a.shape[2:]) for a in jax.vmap(
                lambda mm, qq: robot.camera_capsules(arm, mm, qq))(m, q))

            def behind(pts):
                s = np.linspace(0.0, 0.98, 200)[None, :, None, None]
                line = c + s * (pts[:, None, None, :] - c)              # [P, 200, 1, 3]
                ab = p1 - p0
                u = np.clip(np.einsum("psld,ld->psl", line - p0, ab) / np.sum(ab * ab, -1), 0, 1)
                d = np.linalg.norm(line - (p0 + u[..., None] * ab), axis=-1)
                return (d < rad - 1e-3).any(axis=(1, 2))

            assert not behind(tr.camera.points[b, 0, r]).any()
            verts = arm_run["frames"][b, r * ARM.replan_frames - 1, : g.num_vertices]
            hidden_any += int(behind(verts).sum())
    assert hidden_any > 0  # the arms did stand between the camera and the garment


def test_gif_draws_the_arms(tmp_path, arm_run, garments):
    from PIL import Image

    from mfjax import render
    from experiments.fold import arm_meshes

    g = garments[0]
    frames = arm_run["frames"][0][:, : g.num_vertices]
    ov_v, ov_f = arm_meshes(jax.tree.map(lambda a: a[:1], arm_run["mounts"]), arm_run["trace"].arm.q[0])
    assert ov_v.shape[0] == frames.shape[0] and ov_f.max() < ov_v.shape[1]
    path = render.render_mesh_gif(frames, g.faces, tmp_path / "arm.gif", overlay=(ov_v, ov_f))
    plain = render.render_mesh_gif(frames, g.faces, tmp_path / "plain.gif")
    a = np.asarray(Image.open(path).convert("RGB"), np.float32)
    b = np.asarray(Image.open(plain).convert("RGB"), np.float32)
    assert a.shape == b.shape and np.abs(a - b).mean() > 1.0  # the arms change the picture
    with pytest.raises(ValueError, match="overlay"):
        render.render_mesh_gif(frames, g.faces, tmp_path / "bad.gif", overlay=(ov_v[:1], ov_f))


def test_contact_ensemble_runs_only_at_a_stage_first_plan(planner, garments, stages):
    # Later plans keep the held grasp, so the ensemble sits in a branch taken at the
    # stage's first plan only: every op of the ensemble's sample axis (7 samples) is
    # inside a `cond` of the traced floating loop (tracing only; nothing compiles).
    from mfjax.control.closed_loop import fold_closed_loop

    cfg = LoopConfig(replan_frames=2, max_replans=3, settle_frames=0, steps_per_frame=1,
                     num_samples=7)
    model, _ = sim.build_batch(list(garments[:1]), sim.SimParams())
    one = jax.tree.map(lambda a: a[0], model)
    state = sim.init(one)
    ids = jnp.asarray(episode.observation_ids(garments[0].num_vertices, N, 0))
    jaxpr = jax.make_jaxpr(lambda s, k: fold_closed_loop(
        planner, one, s, ids, jnp.asarray(stages.embeddings), (2,), k, cfg))(state, jax.random.PRNGKey(0))
    found = {True: 0, False: 0}

    def walk(jx, in_cond):
        for eqn in jx.eqns:
            if any(getattr(v.aval, "shape", ())[:1] == (cfg.num_samples,) for v in eqn.outvars):
                found[in_cond] += 1
            for name, val in eqn.params.items():
                subs = val if isinstance(val, (tuple, list)) else (val,)
                for sub in subs:
                    sub = getattr(sub, "jaxpr", sub)
                    if hasattr(sub, "eqns"):
                        walk(sub, in_cond or eqn.primitive.name == "cond")

    walk(jaxpr.jaxpr, False)
    assert found[True] > 50 and found[False] == 0, found
