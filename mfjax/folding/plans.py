"""Heuristic fold plans: grasp points from keypoints, targets by reflection, arc paths.

Everything here is a pure JAX function of one garment's *current* vertex positions and
its keypoint vertex ids, so a batch of garments of one category folds as
`jit(vmap(...))`. Category and stage are Python strings (static): they pick the geometry.

Geometry (the garment frame of `mfjax.garments.garment`: its left at -x, hem at -y):
  * sleeve stages ("left"/"right" of tops): the side of the garment (sleeve and torso
    side) is folded in over a vertical line inside the armpit; one gripper takes the cuff,
    the other the hem corner; the cuff is clamped onto the torso so a long sleeve ends on
    it, not beyond it;
  * "bottom-up": two grippers take the two ends of the current bottom edge (through all
    layers) and reflect them across the horizontal line half-way between the current
    bottom and top of the garment;
  * pants "left"/"right": two grippers take the leg's outer cuff and waist corner and
    reflect them across the vertical line through the crotch (one leg onto the other).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfjax import geometry
from mfjax.folding.stages import check_stage, num_grippers

NUM_GRIPPERS = 2
# Sleeve stages fold the side in over a line this fraction of the armpit width inside.
SIDE_FOLD_FRACTION = 0.28
BOTTOM_BAND = 0.04   # m: the vertices this close to the lowest one form the bottom edge
CORNER_INSET = 0.03  # m: bottom-up grasps this far in from the ends of the bottom edge
PLACE_RADIUS = 0.03  # m: a grasp is placed on the highest cloth this close to its target's xy
STACK_RADIUS = 0.025  # m: a grasp's stack is the cloth within this horizontal distance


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
    # Peak lift / horizontal distance. Below 1/2 on purpose: at the top of the arc the
    # gripper is above the fold line, and the cloth between the crease and the grasp is
    # dist / 2 long, so a lift >= dist / 2 pulls it taut and drags the rest of the garment
    # towards the crease (measured at 0.55: the stationary leg of pants dragged and the
    # swinging leg landing crumpled, pants 0.68; 0.3 keeps slack).
    lift_ratio: float = struct.field(pytree_node=False, default=0.3)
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


def plan_stage(category: str, side: str, positions, keypoints, vertex_mask=None) -> FoldPlan:
    """The heuristic grasps of one stage from the garment's current state.

    Args:
      category, side: static strings (see `mfjax.folding.stages`).
      positions: float32 [V, 3] current vertex positions.
      keypoints: dict name -> int32 scalar vertex id (`Garment.keypoints`, as arrays to
        vmap over garments).
      vertex_mask: bool [V], the real (not padding) vertices; default all.
    Returns:
      FoldPlan with grasp points and targets in world coordinates.
    """
    check_stage(category, side)
    kp = lambda n: _kp(positions, keypoints, n)  # noqa: E731
    if vertex_mask is None:
        vertex_mask = jnp.ones(positions.shape[0], bool)
    if side == "bottom-up":
        return _plan_bottom_up(positions, vertex_mask)
    if category == "pants":
        return _plan_pants(side, kp)
    # Sleeve stage of a top: fold the side (sleeve and the side of the torso) in over a
    # vertical line `SIDE_FOLD_FRACTION` of the armpit-to-armpit width inside the armpit.
    # One gripper takes the cuff, the other the hem corner of that side.
    s = side
    o = "right" if s == "left" else "left"
    sign = 1.0 if s == "left" else -1.0  # direction from this side towards the middle
    cuff, hem = kp(f"{s}_cuff"), kp(f"{s}_hem")
    a_s, a_o = kp(f"{s}_armpit"), kp(f"{o}_armpit")
    width = jnp.abs(a_o[0] - a_s[0])
    fold_x = a_s[0] + sign * SIDE_FOLD_FRACTION * width
    line_a = jnp.stack([fold_x, 0.0, 0.0]).astype(positions.dtype)
    line_b = line_a + jnp.array([0.0, 1.0, 0.0], positions.dtype)
    hem_target = _reflect_across_line(hem, line_a, line_b)
    cuff_target = _reflect_across_line(cuff, line_a, line_b)
    # Keep the cuff on the torso: a long sleeve reflected across the line would stick out
    # beyond the other side; clamp it between the fold line and the other armpit.
    lo_x, hi_x = jnp.minimum(fold_x, a_o[0]), jnp.maximum(fold_x, a_o[0])
    inset = 0.1 * width
    hem_y = 0.5 * (kp("left_hem")[1] + kp("right_hem")[1])
    top_y = jnp.minimum(kp("left_shoulder")[1], kp("right_shoulder")[1])
    span = top_y - hem_y
    tx = jnp.clip(cuff_target[0], lo_x + inset, hi_x - inset)
    ty = jnp.clip(cuff_target[1], hem_y + 0.1 * span, top_y - 0.05 * span)
    cuff_target = jnp.stack([tx, ty, cuff_target[2]])
    return FoldPlan(
        grasp_points=jnp.stack([cuff, hem]),
        targets=jnp.stack([cuff_target, hem_target]),
        active=jnp.array([True, True]),
    )


def _plan_bottom_up(positions, vertex_mask) -> FoldPlan:
    """Fold the garment's current bottom edge up onto its top half.

    Works on whatever the earlier stages left: the grippers take the two ends of the
    current bottom edge (the lowest band of vertices, inset from its ends) at the middle
    of the stack's height, so they hold every layer there, and reflect them across the
    horizontal line half-way between the current bottom and top.
    """
    x, y = positions[:, 0], positions[:, 1]
    big = jnp.asarray(1e3, positions.dtype)
    y_lo = jnp.min(jnp.where(vertex_mask, y, big))
    y_hi = jnp.max(jnp.where(vertex_mask, y, -big))
    band = vertex_mask & (y < y_lo + BOTTOM_BAND)
    x_l = jnp.min(jnp.where(band, x, big)) + CORNER_INSET
    x_r = jnp.max(jnp.where(band, x, -big)) - CORNER_INSET
    fold_y = 0.5 * (y_lo + y_hi)

    def corner(cx):
        d2 = (x - cx) ** 2 + (y - y_lo) ** 2
        i = jnp.argmin(jnp.where(band, d2, big))
        return pinch_point(positions, positions[i])

    grasp = jnp.stack([corner(x_l), corner(x_r)])
    target = grasp.at[:, 1].set(2.0 * fold_y - grasp[:, 1])
    return FoldPlan(grasp_points=grasp, targets=target, active=jnp.array([True, True]))


def pinch_point(positions, p):
    """p [3], a point of `positions` [N, 3], lowered or raised to half the height of the
    cloth stack within `STACK_RADIUS` of its xy: a gripper closing there holds every
    layer of the stack, not the top or bottom one alone."""
    return p.at[2].set(0.5 * geometry.stack_height(positions, p[:2], STACK_RADIUS))


def _plan_pants(side, kp) -> FoldPlan:
    s = side
    crotch = kp("crotch")
    a = crotch
    b = crotch + jnp.array([0.0, 1.0, 0.0], crotch.dtype)
    grasp = jnp.stack([kp(f"{s}_cuff_outer"), kp(f"{s}_waist")])
    target = _reflect_across_line(grasp, a, b)
    return FoldPlan(grasp_points=grasp, targets=target, active=jnp.array([True, True]))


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
    place_z = jax.vmap(lambda p: geometry.stack_height(positions, p[:2], PLACE_RADIUS))(plan.targets)
    targets = plan.targets.at[:, 2].set(place_z + timing.place_height)
    paths = jax.vmap(
        lambda a, b: arc_path(a, b, T, M, timing.speed, timing.lift_ratio, dt)
    )(plan.grasp_points, targets)  # [2, T, 3]
    on = (jnp.arange(T) < M)[:, None] & plan.active[None, :]
    return jnp.swapaxes(paths, 0, 1), on


def gripper_count(category: str, side: str) -> int:
    return num_grippers(category, side)
