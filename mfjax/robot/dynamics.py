"""The arm stepped by MJX: joint position servos tracking a planned joint path.

`track_joint_path` runs `mjx.step` with the MJCF's position actuators following a joint
path (linearly interpolated between waypoints) and returns the joint angles and fingertip
positions the simulated arm actually had at every waypoint. Gravity is compensated on
the links (`gravcomp` in the MJCF), as the xArm's controller does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from mfjax.robot.arm import NUM_JOINTS, Arm, Mount, fingertip


def init_data(arm: Arm, q: jax.Array) -> mjx.Data:
    """MJX data at rest at joint angles q [6] (fingers open)."""
    qpos = jnp.zeros(arm.nq, jnp.float32).at[:NUM_JOINTS].set(q)
    ctrl = jnp.zeros(arm.model.nu, jnp.float32).at[:NUM_JOINTS].set(q)
    return mjx.make_data(arm.model).replace(qpos=qpos, ctrl=ctrl)


def track_joint_path(arm: Arm, mount: Mount, data: mjx.Data, q_path: jax.Array,
                     steps_per_waypoint: int, gripper_closed: jax.Array | bool = False):
    """Steps the arm through q_path [k, 6], `steps_per_waypoint` MJX steps per waypoint.

    Returns (final mjx.Data, q float32 [k, 6] after each waypoint's steps, fingertip
    float32 [k, 3] there, table frame).
    """
    n = steps_per_waypoint
    q_prev = data.ctrl[:NUM_JOINTS]
    targets = jnp.concatenate([q_prev[None], q_path], 0)
    fingers = jnp.where(jnp.asarray(gripper_closed), 0.03, 0.0)

    def per_waypoint(d, i):
        def per_step(dd, s):
            a = (s + 1.0) / n
            q = targets[i] * (1.0 - a) + targets[i + 1] * a
            ctrl = dd.ctrl.at[:NUM_JOINTS].set(q).at[NUM_JOINTS:].set(fingers)
            return mjx.step(arm.model, dd.replace(ctrl=ctrl)), None

        d, _ = jax.lax.scan(per_step, d, jnp.arange(n, dtype=jnp.float32))
        # d.site_xpos is from the start of the last step; the tip at the new qpos:
        tip = fingertip(arm, mount, d.qpos[:NUM_JOINTS])
        return d, (d.qpos[:NUM_JOINTS], tip)

    data, (q, tip) = jax.lax.scan(per_waypoint, data, jnp.arange(q_path.shape[0]))
    return data, q, tip
