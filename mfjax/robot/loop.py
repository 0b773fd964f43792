"""The arms in the closed loop (`LoopConfig(robot="arm")`): stage start, segments, retreat.

Gripper g is driven by arm g (`ArmSetup.mounts`, two arms). What the closed loop calls:

- at a stage's first plan, `start_stage`: which arm takes which contact (`assign_arms`:
  the arm that reaches it, the nearer one when both do) and each arm's joint angles at
  its contact (multi-start IK, tool down). An arm whose contact is unreachable or would
  put a link into the table skips its grasp (reported) and parks (`PARK_Q`).
- for every segment, `execute_segment`: the gripper waypoints [2, k, 3] become joint paths
  (warm-started IK within the box the joint speed limits allow per frame,
  `plan_joint_path`); the simulator's grippers are
  placed at the arm's fingertip (forward kinematics of the joint angles interpolated per
  simulator step), never at a waypoint the arm did not reach; the links are collision
  capsules for the cloth (`rollout_with_arms`: the free vertices are pushed out of them
  `splits` times a simulator step).
- after a stage's release, `retreat`: the arms head for their park pose in joint space
  (the fingertips rise first) while the cloth settles.

The approach to a grasp (open gripper, in the air above the cloth) is not simulated: at a
stage's start each arm is placed at its IK solution (the untimed approach of
`reach_start`). Everything is pure and static-shaped (jit, vmap over garments).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfjax import sim
from mfjax.robot.arm import PARK_Q, Arm, Mount, fingertip, load_arm, outline_mounts
from mfjax.robot.coupling import interpolate_joint_path, rollout_with_arms
from mfjax.robot.plan import assign_arms, execute_waypoints


@struct.dataclass
class ArmSetup:
    """The two arms of one garment's fold.

    arm: the Arm (shared). mounts: Mount with pos [2, 3], yaw [2] (a batch of garments:
    [B, 2, 3], [B, 2]; vmap over it). q_park: float32 [2, 6] (or [B, 2, 6]).
    """

    arm: Arm
    mounts: Mount
    q_park: jax.Array


def make_arm_setup(vertices, arm: Arm | None = None, **mount_kwargs) -> ArmSetup:
    """ArmSetup for B garments (`vertices`: B arrays [V_b, 3]), a leading [B] axis on
    mounts and q_park: the bases fitted to each garment's outline (`outline_mounts`).
    The arm itself is unbatched: vmap over (mounts, q_park) and rebuild the ArmSetup
    inside, closing over the arm."""
    arm = arm or load_arm()
    mounts = outline_mounts(vertices, **mount_kwargs)
    q_park = jnp.broadcast_to(jnp.asarray(PARK_Q, jnp.float32), (mounts.pos.shape[0], 2, 6))
    return ArmSetup(arm=arm, mounts=mounts, q_park=q_park)


@struct.dataclass
class SegmentStats:
    """What the arms could not do in one segment (active arms only).

    unreachable: int32 [] waypoints the IK did not solve to tolerance within the joint
      limits (ignoring speed), or under the table (`plan_joint_path`).
    colliding: int32 [] waypoints whose IK solution had a link in the table (held).
    speed_limited: int32 [] waypoints reachable, but not within the joint speed limit
      (the speed-bounded pose the arm took ended more than the tolerance away).
    max_error: float32 [] largest |waypoint - fingertip|, m.
    """

    unreachable: jax.Array
    colliding: jax.Array
    speed_limited: jax.Array
    max_error: jax.Array


def fingertips(setup: ArmSetup, q: jax.Array) -> jax.Array:
    """Fingertips [..., 2, 3] (table frame) of the two arms at q [..., 2, 6]."""
    flat = q.reshape((-1, 2, 6))
    tips = jax.vmap(lambda qq: jax.vmap(lambda m, q1: fingertip(setup.arm, m, q1))(
        setup.mounts, qq))(flat)
    return tips.reshape(q.shape[:-1] + (3,))


def start_stage(setup: ArmSetup, contacts: jax.Array, valid: jax.Array, key: jax.Array):
    """Arms for a stage's grasps.

    Args:
      contacts: float32 [2, 3], the contact slots' positions; valid: bool [2].
    Returns:
      (perm int32 [2]: arm g takes contact slot perm[g]; q float32 [2, 6]: each arm at
       its contact, or parked; ok bool [2]: arm g grasps; skipped bool [2]: arm g's
       contact was valid but unreachable or colliding).
    """
    perm, res, ok = assign_arms(setup.arm, setup.mounts, contacts, valid, key)
    q = jnp.where(ok[:, None], res.q, setup.q_park)
    return perm, q, ok, valid[perm] & ~ok


def execute_segment(setup: ArmSetup, model: sim.ClothModel, state: sim.ClothState,
                    q_start: jax.Array, waypoints: jax.Array, active: jax.Array,
                    steps_per_frame: int, *, splits: int = 3, margin: float = 0.004,
                    **plan_kwargs):
    """Runs one closed-loop segment with the arms.

    Args:
      setup: the arms; model, state: the cloth (one garment).
      q_start: float32 [2, 6], the arms before the segment.
      waypoints: float32 [2, k, 3], gripper targets at the end of each frame.
      active: bool [2]; an active arm's gripper is closed, an inactive arm holds still.
      steps_per_frame: simulator steps per frame (static).
      splits: capsule push-outs per simulator step (static; divides the substeps).
      margin: m, cloth clearance from the links.
      **plan_kwargs: to `plan_joint_path` (iterations, tol, speed_scale, ...).
    Returns:
      (state, frames float32 [k, V, 3], q_end float32 [2, 6], q_frames float32 [k, 2, 6],
       gripper_pos float32 [k, 2, 3], gripper_on bool [k, 2] (the simulator's, at each
       frame's end), SegmentStats).
    """
    k = waypoints.shape[1]
    dt = steps_per_frame * model.params.dt
    _, paths, q_end = execute_waypoints(setup.arm, setup.mounts, waypoints, q_start, active,
                                        dt, **plan_kwargs)
    q_steps = interpolate_joint_path(q_start, paths.q, steps_per_frame)  # [T, 2, 6]
    ctrl = sim.Control(gripper_pos=fingertips(setup, q_steps),
                       gripper_on=jnp.broadcast_to(active, (k * steps_per_frame, 2)))
    state, frames, (gp, gon) = rollout_with_arms(model, state, ctrl, setup.arm, setup.mounts,
                                                 q_start, q_steps, steps_per_frame,
                                                 record_grippers=True, splits=splits,
                                                 margin=margin)
    on = active[:, None]
    stats = SegmentStats(
        unreachable=jnp.sum(on & ~paths.reachable).astype(jnp.int32),
        colliding=jnp.sum(on & paths.collides).astype(jnp.int32),
        speed_limited=jnp.sum(on & paths.speed_limited).astype(jnp.int32),
        max_error=jnp.max(jnp.where(on, paths.error, 0.0)))
    return state, frames, q_end, jnp.swapaxes(paths.q, 0, 1), gp, gon, stats


def park_target(setup: ArmSetup, q: jax.Array) -> jax.Array:
    """The park pose [2, 6] nearest to q [2, 6]: the +-360 deg joints (1, 4, 6) turned by
    the shortest way, within the limits."""
    d = setup.q_park - q
    wraps = jnp.array([True, False, False, True, False, True])
    d = jnp.where(wraps, (d + jnp.pi) % (2.0 * jnp.pi) - jnp.pi, d)
    return jnp.clip(q + d, setup.arm.q_lower, setup.arm.q_upper)


def retreat(setup: ArmSetup, model: sim.ClothModel, state: sim.ClothState, q_start: jax.Array,
            num_frames: int, steps_per_frame: int, *, splits: int = 3, margin: float = 0.004,
            speed_scale: float = 1.0):
    """The grippers open and the arms move towards their park pose in joint space (within
    the joint speed limits) while the cloth settles. From a tool-down grasp pose that
    path lifts the fingertip first (>= 9 cm in its first 30 %, never lower than its
    start, over 200 random grasp poses), so the links leave the cloth upwards.

    Returns (state, frames [num_frames, V, 3], q_end [2, 6], q_frames [num_frames, 2, 6],
    gripper_pos [num_frames, 2, 3], gripper_on [num_frames, 2]); the park pose need not
    be reached (the next stage's approach is not simulated)."""
    k = num_frames
    dt = steps_per_frame * model.params.dt
    target = park_target(setup, q_start)
    max_dq = setup.arm.qd_max * (speed_scale * dt)

    def one(q, _):
        q = q + jnp.clip(target - q, -max_dq, max_dq)
        return q, q

    q_end, q_frames = jax.lax.scan(one, q_start, None, length=k)  # [k, 2, 6]
    q_steps = interpolate_joint_path(q_start, jnp.swapaxes(q_frames, 0, 1), steps_per_frame)
    ctrl = sim.Control(gripper_pos=fingertips(setup, q_steps),
                       gripper_on=jnp.zeros((k * steps_per_frame, 2), bool))
    state, frames, (gp, gon) = rollout_with_arms(model, state, ctrl, setup.arm, setup.mounts,
                                                 q_start, q_steps, steps_per_frame,
                                                 record_grippers=True, splits=splits,
                                                 margin=margin)
    return state, frames, q_end, q_frames, gp, gon


@struct.dataclass
class ArmTrace:
    """What the arms did in a closed-loop fold (one garment; T = all frames of the fold,
    aligned with `LoopTrace.frames`; S stages).

    q: float32 [T, 2, 6], joint angles at each frame's end.
    gripper_pos: float32 [T, 2, 3], the simulator's grippers then; gripper_on: bool [T, 2].
    perm: int32 [S, 2], arm g took the contact slot perm[g] of the stage's first plan.
    grasp_ok: bool [S, 2], arm g grasped in the stage.
    grasp_skipped: bool [S, 2], arm g's contact was valid but unreachable or colliding.
    unreachable, colliding, speed_limited: int32 [S], waypoints of active arms (summed
      over the stage's segments; see `SegmentStats`).
    max_error: float32 [S], largest |waypoint - fingertip| of an active arm, m.
    """

    q: jax.Array
    gripper_pos: jax.Array
    gripper_on: jax.Array
    perm: jax.Array
    grasp_ok: jax.Array
    grasp_skipped: jax.Array
    unreachable: jax.Array
    colliding: jax.Array
    speed_limited: jax.Array
    max_error: jax.Array
