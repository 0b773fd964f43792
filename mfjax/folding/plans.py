"""Heuristic fold plans: grasp points from keypoints, targets by reflection, arc paths.

Everything here is a pure JAX function of one garment's *current* vertex positions and
its keypoint vertex ids, so a batch of garments of one category folds as
`jit(vmap(...))`. Category and stage are Python strings (static): they pick the geometry.

Geometry (the garment frame of `mfjax.garments.garment`: its left at -x, hem at -y):
  * sleeve stages ("left"/"right" of tops): one gripper takes the cuff and lays it across
    the line through the armpit and the shoulder (the sleeve's seam to the body), clamped
    inside the torso so a long sleeve ends on the torso, not beyond it;
  * "bottom-up": two grippers take the two lowest corner keypoints and reflect them across
    the horizontal line half-way between the bottom and the top of the garment;
  * pants "left"/"right": two grippers take the leg's outer cuff and waist corner and
    reflect them across the vertical line through the crotch (one leg onto the other).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfjax.folding.stages import check_stage, num_grippers

NUM_GRIPPERS = 2


@struct.dataclass
class FoldPlan:
    """One stage's grasps.

    grasp_points: float32 [2, 3] where each gripper closes (world, metres).
    targets: float32 [2, 3] where each gripper lets go.
    active: bool [2]; gripper 1 is inactive in one-gripper stages.
    """

    grasp_points: jax.Array
    targets: jax.Array
    active: jax.Array


@struct.dataclass
class FoldTiming:
    """How a stage maps onto simulator steps and dataset frames (all static).

    A stage lasts `frames` dataset frames of `steps_per_frame` simulator steps; the
    grippers move during the first `move_frames`, let go, and the cloth settles for the
    rest. Frame 0 of a stage's trajectory is the state before it.
    """

    frames: int = struct.field(pytree_node=False, default=20)
    move_frames: int = struct.field(pytree_node=False, default=14)
    steps_per_frame: int = struct.field(pytree_node=False, default=6)
    speed: float = struct.field(pytree_node=False, default=0.5)  # m/s along the path
    lift_ratio: float = struct.field(pytree_node=False, default=0.55)  # lift / distance
    place_height: float = struct.field(pytree_node=False, default=0.012)  # above the stack

    @property
    def num_steps(self) -> int:
        return self.frames * self.steps_per_frame

    @property
    def move_steps(self) -> int:
        return self.move_frames * self.steps_per_frame


def _reflect_across_line(p, a, b):
    """Reflect xy of p [.., 3] across the line through a and b (xy); z unchanged."""
    d = (b - a)[:2]
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
    v = p[..., :2] - a[:2]
    along = jnp.sum(v * d, axis=-1, keepdims=True) * d
    xy = a[:2] + 2.0 * along - v
    return jnp.concatenate([xy, p[..., 2:]], axis=-1)


def _kp(positions, keypoints, name):
    return positions[keypoints[name]]


def plan_stage(category: str, side: str, positions, keypoints) -> FoldPlan:
    """The heuristic grasps of one stage from the garment's current state.

    Args:
      category, side: static strings (see `mfjax.folding.stages`).
      positions: float32 [V, 3] current vertex positions.
      keypoints: dict name -> int32 scalar vertex id (`Garment.keypoints`, as arrays to
        vmap over garments).
    Returns:
      FoldPlan with grasp points and targets in world coordinates.
    """
    check_stage(category, side)
    kp = lambda n: _kp(positions, keypoints, n)  # noqa: E731
    zero = jnp.zeros(3, positions.dtype)
    if category == "pants":
        return _plan_pants(side, kp)
    if side == "bottom-up":
        lo_l, lo_r = kp("left_hem"), kp("right_hem")
        top_y = 0.5 * (kp("left_shoulder")[1] + kp("right_shoulder")[1])
        return _plan_bottom_up(lo_l, lo_r, top_y)
    # Sleeve of a top (short- or long-sleeve).
    s = side
    o = "right" if s == "left" else "left"
    cuff = kp(f"{s}_cuff")
    armpit, shoulder = kp(f"{s}_armpit"), kp(f"{s}_shoulder")
    target = _reflect_across_line(cuff, armpit, shoulder)
    # Keep the cuff on the torso: between the armpits, above the hem, below the shoulders.
    a_s, a_o = armpit, kp(f"{o}_armpit")
    lo_x, hi_x = jnp.minimum(a_s[0], a_o[0]), jnp.maximum(a_s[0], a_o[0])
    inset = 0.12 * (hi_x - lo_x)
    hem_y = 0.5 * (kp("left_hem")[1] + kp("right_hem")[1])
    top_y = jnp.minimum(kp("left_shoulder")[1], kp("right_shoulder")[1])
    span = top_y - hem_y
    tx = jnp.clip(target[0], lo_x + inset, hi_x - inset)
    ty = jnp.clip(target[1], hem_y + 0.1 * span, top_y - 0.1 * span)
    target = jnp.stack([tx, ty, target[2]])
    return FoldPlan(
        grasp_points=jnp.stack([cuff, zero]),
        targets=jnp.stack([target, zero]),
        active=jnp.array([True, False]),
    )


def _plan_bottom_up(lo_l, lo_r, top_y) -> FoldPlan:
    bottom_y = 0.5 * (lo_l[1] + lo_r[1])
    fold_y = 0.5 * (bottom_y + top_y)
    grasp = jnp.stack([lo_l, lo_r])
    # Pull the corners slightly inwards so the grippers take cloth, not the corner tip.
    target = grasp.at[:, 1].set(2.0 * fold_y - grasp[:, 1])
    return FoldPlan(grasp_points=grasp, targets=target, active=jnp.array([True, True]))


def _plan_pants(side, kp) -> FoldPlan:
    if side == "bottom-up":
        # The outer cuffs of whichever legs lie where: take the lowest outer cuff points.
        l, r = kp("left_cuff_outer"), kp("right_cuff_outer")
        li, ri = kp("left_cuff_inner"), kp("right_cuff_inner")
        top_y = 0.5 * (kp("left_waist")[1] + kp("right_waist")[1])
        # After a leg fold both legs lie stacked: grasp the stack's two cuff corners
        # (top layer); before it, the two outer cuffs.
        stacked = jnp.abs(l[0] - r[0]) < 0.5 * jnp.abs(li[0] - l[0]) + 0.05
        left_pt = jnp.where(stacked, jnp.where(l[2] > r[2], l, r), l)
        right_pt = jnp.where(stacked, jnp.where(l[2] > r[2], li, ri), r)
        pts = jnp.stack([left_pt, right_pt])
        order = jnp.argsort(pts[:, 0])
        pts = pts[order]
        return _plan_bottom_up(pts[0], pts[1], top_y)
    s = side
    crotch = kp("crotch")
    a = crotch
    b = crotch + jnp.array([0.0, 1.0, 0.0], crotch.dtype)
    grasp = jnp.stack([kp(f"{s}_cuff_outer"), kp(f"{s}_waist")])
    target = _reflect_across_line(grasp, a, b)
    return FoldPlan(grasp_points=grasp, targets=target, active=jnp.array([True, True]))


def _stack_height(positions, xy, radius):
    """Highest vertex z within `radius` of xy [2] (the table, 0, if none)."""
    d2 = jnp.sum((positions[:, :2] - xy) ** 2, axis=-1)
    return jnp.max(jnp.where(d2 < radius**2, positions[:, 2], 0.0))


def arc_path(start, end, num_steps: int, move_steps: int, speed: float, lift_ratio: float, dt: float):
    """Gripper positions [num_steps, 3] along an arc from `start` to `end`.

    The lift is `lift_ratio` × the horizontal distance; the gripper travels at about
    `speed` m/s (eased at both ends), finishing no later than `move_steps`, then holds.
    """
    dist = jnp.linalg.norm((end - start)[:2])
    duration = jnp.clip(dist / speed, 0.25 * move_steps * dt, move_steps * dt)
    t = (jnp.arange(num_steps, dtype=jnp.float32) + 1.0) * dt
    u = jnp.clip(t / duration, 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)  # smoothstep: zero velocity at both ends
    base = start[None, :] * (1.0 - s[:, None]) + end[None, :] * s[:, None]
    lift = lift_ratio * dist * jnp.sin(jnp.pi * s)
    return base.at[:, 2].add(lift)


def stage_controls(plan: FoldPlan, positions, timing: FoldTiming, dt: float):
    """Simulator controls of one stage.

    Args:
      plan: the stage's FoldPlan.
      positions: float32 [V, 3] current vertex positions (for the heights to place at).
      timing: FoldTiming (static).
      dt: simulator step in seconds.
    Returns:
      (gripper_pos float32 [T, 2, 3], gripper_on bool [T, 2]) with T = timing.num_steps.
    """
    T, M = timing.num_steps, timing.move_steps
    # Place on top of what is at the target, a little above it.
    place_z = jax.vmap(lambda p: _stack_height(positions, p[:2], 0.03))(plan.targets)
    targets = plan.targets.at[:, 2].set(place_z + timing.place_height)
    paths = jax.vmap(
        lambda a, b: arc_path(a, b, T, M, timing.speed, timing.lift_ratio, dt)
    )(plan.grasp_points, targets)  # [2, T, 3]
    on = (jnp.arange(T) < M)[:, None] & plan.active[None, :]
    return jnp.swapaxes(paths, 0, 1), on


def gripper_count(category: str, side: str) -> int:
    return num_grippers(category, side)
