"""Coupling of the arms with the cloth simulator, without changing the simulator.

The links are capsules (`capsules.capsules`). A frame of the simulator is split into
`splits` shorter `sim.step`s (dt / splits, substeps / splits each: the same substep
length), and after each the free vertices are projected out of the capsules (placed
at that instant by linear interpolation of their end points over the frame) and lose
the velocity that points into them. Once per whole frame is not enough: the stretch
solve of 15 substeps pulls a draped sheet through a link (tested), 5 splits hold it.
For contact in every substep, call `push_out_of_capsules` inside the simulator's
substep instead. Grasped vertices are left to their gripper.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mfjax import sim
from mfjax.robot.arm import Arm, Mount
from mfjax.robot.capsules import capsules, push_out_of_capsules


def arm_capsules(arm: Arm, mounts: Mount, q: jax.Array):
    """Capsules of G arms at q [G, 6], flattened: (p0 [G*L, 3], p1 [G*L, 3], r [G*L])."""
    p0, p1, r = jax.vmap(lambda m, qq: capsules(arm, m, qq))(mounts, q)
    return p0.reshape(-1, 3), p1.reshape(-1, 3), r.reshape(-1)


def apply_capsules(model: sim.ClothModel, state: sim.ClothState, p0, p1, radius,
                   margin: float = 0.004, friction: float = 0.5) -> sim.ClothState:
    """The state with its free, real vertices outside the capsules (+ margin), their
    velocity component into the capsule surface removed and their tangential velocity
    scaled by (1 - friction) (cloth does not slide freely on a link)."""
    movable = (state.grasp_owner < 0) & model.vertex_mask
    x0 = state.positions
    x = push_out_of_capsules(x0, p0, p1, radius, movable, margin)
    push = x - x0
    n2 = jnp.sum(push * push, axis=-1, keepdims=True)
    n = push / jnp.sqrt(jnp.maximum(n2, 1e-20))
    vn = jnp.sum(state.velocities * n, axis=-1, keepdims=True)
    vt = state.velocities - vn * n
    v_touch = (1.0 - friction) * vt + jnp.maximum(vn, 0.0) * n
    v = jnp.where(n2 > 0, v_touch, state.velocities)
    return state.replace(positions=x, velocities=v)


def split_model(model: sim.ClothModel, splits: int) -> sim.ClothModel:
    """The model with dt / splits and substeps / splits (same substep length)."""
    p = model.params
    if splits < 1 or p.substeps % splits:
        raise ValueError(f"splits ({splits}) must divide the substeps ({p.substeps})")
    sub = p.substeps // splits
    return model.replace(params=p.replace(dt=p.dt / splits, substeps=sub,
                                          collision_every=math.gcd(p.collision_every, sub)))


def step_with_capsules(model: sim.ClothModel, state: sim.ClothState, control: sim.Control,
                       caps_start, caps_end, *, splits: int = 5, self_collision: bool = True,
                       margin: float = 0.004, friction: float = 0.5) -> sim.ClothState:
    """One simulator frame with capsule contact `splits` times in it.

    caps_start, caps_end: (p0 [L, 3], p1 [L, 3], radius [L]) at the frame's start and end.
    The grippers move linearly from where the simulator would start them to
    control.gripper_pos over the frame (as `sim.step` moves them over its substeps).
    """
    sub = split_model(model, splits)
    on = control.gripper_on.astype(bool)
    start = jnp.where((state.gripper_on & on)[:, None], state.gripper_pos, control.gripper_pos)
    end = control.gripper_pos.astype(jnp.float32)

    # One traced copy of the simulator step for all splits (a scan, not an unrolled loop):
    # the closed loop compiles this inside its own scans.
    def one(s, a):
        c = control.replace(gripper_pos=start + (end - start) * a)
        s = sim.step(sub, s, c, self_collision)
        p0 = caps_start[0] + (caps_end[0] - caps_start[0]) * a
        p1 = caps_start[1] + (caps_end[1] - caps_start[1]) * a
        return apply_capsules(sub, s, p0, p1, caps_end[2], margin, friction), None

    fractions = (jnp.arange(splits, dtype=jnp.float32) + 1.0) / splits
    state, _ = jax.lax.scan(one, state, fractions)
    return state


def step_with_arms(model: sim.ClothModel, state: sim.ClothState, control: sim.Control, arm: Arm,
                   mounts: Mount, q_start: jax.Array, q_end: jax.Array, **kwargs) -> sim.ClothState:
    """One frame with the G arms moving from q_start to q_end [G, 6] (kwargs: to
    `step_with_capsules`)."""
    return step_with_capsules(model, state, control, arm_capsules(arm, mounts, q_start),
                              arm_capsules(arm, mounts, q_end), **kwargs)


def interpolate_joint_path(q_start: jax.Array, q_frames: jax.Array, steps_per_frame: int) -> jax.Array:
    """Per-step joint angles [k * spf, G, 6] between q_start [G, 6] and the frame
    waypoints q_frames [G, k, 6] (linear; the last step of frame i is q_frames[:, i])."""
    g, k, _ = q_frames.shape
    pts = jnp.concatenate([q_start[:, None], q_frames], axis=1)  # [G, k+1, 6]
    t = (jnp.arange(k * steps_per_frame, dtype=jnp.float32) + 1.0) / steps_per_frame
    i0 = jnp.clip(jnp.floor(t).astype(jnp.int32), 0, k - 1)
    a = (t - i0)[None, :, None]
    q = pts[:, i0] * (1.0 - a) + pts[:, i0 + 1] * a
    return jnp.swapaxes(q, 0, 1)


def rollout_with_arms(model, state, controls: sim.Control, arm: Arm, mounts: Mount,
                      q_start: jax.Array, q_steps: jax.Array, record_every: int = 1,
                      record_grippers: bool = False, **kwargs):
    """`sim.rollout` with the arms: controls with a leading [T], q_start [G, 6] and
    q_steps [T, G, 6] (the arms at the end of each step; `interpolate_joint_path`).

    Returns (final state, frames float32 [T // record_every, V, 3]) like `sim.rollout`;
    with `record_grippers` (static) also (gripper_pos float32 [T // record_every, G, 3],
    gripper_on bool [T // record_every, G]) of the simulator's state at those frames."""
    t = controls.gripper_pos.shape[0]
    if t % record_every or q_steps.shape[0] != t:
        raise ValueError(f"rollout_with_arms: {t} steps, {q_steps.shape[0]} joint steps, "
                         f"record_every={record_every}")

    def one(carry, xs):
        s, q0 = carry
        c, q1 = xs
        s = step_with_arms(model, s, c, arm, mounts, q0, q1, **kwargs)
        return (s, q1), None

    def rec(carry, xs):
        carry, _ = jax.lax.scan(one, carry, xs)
        s = carry[0]
        return carry, ((s.positions, s.gripper_pos, s.gripper_on) if record_grippers
                       else s.positions)

    xs = jax.tree.map(lambda a: a.reshape((t // record_every, record_every) + a.shape[1:]),
                      (controls, q_steps))
    (state, _), frames = jax.lax.scan(rec, (state, q_start), xs)
    if record_grippers:
        return state, frames[0], (frames[1], frames[2])
    return state, frames
