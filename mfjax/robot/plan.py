"""Joint paths through fingertip waypoints, and what the arms actually execute.

`plan_joint_path` turns waypoints [k, 3] into joint angles [k, 6] for one arm: each
waypoint is solved by IK warm-started at the previous joint angles within the box the
joint speed limits allow over `dt` seconds (the pose nearest the waypoint the arm can be
in by then); a solution whose links would go into the table is not executed (the arm
holds). The fingertip positions the arm reaches
are returned beside the asked-for ones, so the closed loop moves the cloth where the arm
is, never where an unreachable target is.

`execute_waypoints` is the closed loop's per-segment call for G grippers (one arm each).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mfjax.robot import ik
from mfjax.robot.arm import Arm, Mount, fingertip


@struct.dataclass
class JointPath:
    """What one arm does along k waypoints.

    q: float32 [k, 6] joint angles executed (within joint limits, within speed limits
      between consecutive waypoints and from q_start).
    positions: float32 [k, 3] the fingertip at q (table frame).
    reachable: bool [k] the IK solved the waypoint to tolerance (ignoring speed).
    collides: bool [k] the IK solution had a link in the table (the arm held instead).
    speed_limited: bool [k] reachable, but not within the joint speed limit (the
      speed-bounded pose ended more than `tol` from the waypoint).
    error: float32 [k] |waypoint - positions|, m (tracking error, all causes).
    """

    q: jax.Array
    positions: jax.Array
    reachable: jax.Array
    collides: jax.Array
    speed_limited: jax.Array
    error: jax.Array


def plan_joint_path(arm: Arm, mount: Mount, waypoints: jax.Array, q_start: jax.Array,
                    dt: float, *, iterations: int = 12, tol: float = 2e-3,
                    table_margin: float = 0.0, speed_scale: float = 1.0,
                    orient_weight: float = 0.3, min_height: float = 0.0) -> JointPath:
    """Joint path of one arm through fingertip waypoints [k, 3] (table frame).

    Each waypoint is solved twice, both warm-started at the previous joint angles: once
    within the joint limits alone (is the waypoint reachable at all?) and once within
    the box the joint speed limit allows over `dt` (each joint within `qd_max * dt` of
    its previous angle): that solve is executed, the fingertip as near the waypoint as
    the arm gets at its speed (the redundant joints make up for a joint at its speed
    bound). A waypoint below `min_height` (under the table) is aimed at the point above
    it at that height. If the executed pose would put a link into the table, the arm
    holds.

    Args:
      arm, mount: the arm and its mount.
      waypoints: float32 [k, 3], one per `dt` seconds.
      q_start: float32 [6], the joint angles before the first waypoint.
      dt: seconds between waypoints (the joint speed limit allows `qd_max * dt`).
      iterations: IK iterations per waypoint and solve (warm-started, so few are needed).
      tol: m, reachability tolerance.
      table_margin: m, clearance the links must keep from the table.
      speed_scale: fraction of the published joint speed limit to use.
      orient_weight: the IK's tool-down pull along the path (in the position task's null
        space); 0 keeps the orientation the arm has (the smallest joint motion). 0.3: a
        tilted tool put the palm or wrist into the table on low waypoints (recorded
        closed-loop paths of 20 short-sleeve folds: 25 held waypoints with 0, 2 with 0.3;
        99th-percentile tracking error 45 -> 17 mm).
      min_height: m, lowest fingertip height aimed at (table frame; the table top is 0).
    Returns:
      JointPath (`reachable`: within the joint limits, ignoring speed, and not more than
      `tol` below `min_height`; `speed_limited`: reachable, but the speed-bounded pose ended more
      than `tol` from it).
    """
    waypoints = jnp.asarray(waypoints, jnp.float32)
    if waypoints.ndim != 2 or waypoints.shape[-1] != 3:
        raise ValueError(f"plan_joint_path: waypoints must be [k, 3], got {waypoints.shape}")
    max_dq = arm.qd_max * (speed_scale * dt)

    def one(q_prev, target):
        below = target[2] < min_height - tol
        aim = target.at[2].max(min_height)
        kw = dict(iterations=iterations, tol=tol, table_margin=table_margin,
                  orient_weight=orient_weight)
        free = ik.solve_ik(arm, mount, aim, q_prev, **kw)
        box = dict(lower=q_prev - max_dq, upper=q_prev + max_dq)
        sol = ik.solve_ik(arm, mount, aim, q_prev, **box, **kw)
        q = jnp.where(sol.collides, q_prev, sol.q)
        pos = fingertip(arm, mount, q)
        reach = free.reachable & ~below
        out = (q, pos, reach, sol.collides, reach & ~sol.reachable, jnp.linalg.norm(target - pos))
        return q, out

    _, (q, pos, reach, coll, lim, err) = jax.lax.scan(one, q_start.astype(jnp.float32), waypoints)
    return JointPath(q=q, positions=pos, reachable=reach, collides=coll, speed_limited=lim,
                     error=err)


def reach_start(arm: Arm, mount: Mount, target: jax.Array, key: jax.Array, *,
                num_starts: int = 6, iterations: int = 60, tol: float = 2e-3,
                table_margin: float = 0.0) -> ik.IKResult:
    """Joint angles at a grasp point before a stage (the approach is not timed: the
    gripper is open and the cloth at rest). Multi-start IK (home, two starts aimed at
    the target, random ones); check `.reachable` and `.collides` before grasping there."""
    return ik.solve_ik_multistart(arm, mount, target, key, num_starts, iterations=iterations,
                                  tol=tol, table_margin=table_margin)


def execute_waypoints(arm: Arm, mounts: Mount, waypoints: jax.Array, q_start: jax.Array,
                      active: jax.Array, dt: float, **kwargs):
    """The closed loop's per-segment call: gripper waypoints to arm-executed positions.

    Args:
      arm: the arm model (shared by all grippers).
      mounts: Mount with pos [G, 3], yaw [G] (arm g drives gripper g).
      waypoints: float32 [G, k, 3], the segment's gripper targets.
      q_start: float32 [G, 6], each arm's joint angles before the segment.
      active: bool [G]; an inactive arm holds still (its fingertip is returned).
      dt: seconds per waypoint (the simulator's frame time, times any slow-down).
      **kwargs: to `plan_joint_path`.
    Returns:
      (positions float32 [G, k, 3] to hand to the simulator as the gripper waypoints,
       JointPath with a leading [G] axis, q_end float32 [G, 6]).
    """
    g = waypoints.shape[0]
    if mounts.pos.shape[0] != g or q_start.shape != (g, 6):
        raise ValueError(f"execute_waypoints: {g} grippers but mounts {mounts.pos.shape} "
                         f"and q_start {q_start.shape}")

    def one(mount, way, q0, on):
        hold = jnp.broadcast_to(fingertip(arm, mount, q0), way.shape)
        path = plan_joint_path(arm, mount, jnp.where(on, way, hold), q0, dt, **kwargs)
        return path

    paths = jax.vmap(one)(mounts, waypoints, q_start, active)
    return paths.positions, paths, paths.q[:, -1]


def workspace_grid(x_range=(-0.45, 0.45), y_range=(-0.5, 0.5), heights=(0.0, 0.15, 0.3),
                   spacing: float = 0.05) -> np.ndarray:
    """Table-frame points [M, 3] of a box of the table (the reachability check's grid)."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, spacing)
    ys = np.arange(y_range[0], y_range[1] + 1e-9, spacing)
    g = np.stack(np.meshgrid(xs, ys, np.asarray(heights), indexing="ij"), -1).reshape(-1, 3)
    return g.astype(np.float32)


def reachability(arm: Arm, mounts: Mount, points: jax.Array, key: jax.Array,
                 num_starts: int = 6, table_margin: float = 0.0):
    """Which points [M, 3] each arm reaches without a link in the table.

    Returns bool [G, M] (jit it; M x G x num_starts IK solves)."""
    keys = jax.random.split(key, points.shape[0])

    def per_arm(mount):
        res = jax.vmap(lambda p, k: reach_start(arm, mount, p, k, num_starts=num_starts,
                                                table_margin=table_margin))(points, keys)
        return res.reachable & ~res.collides

    return jax.vmap(per_arm)(mounts)


def assign_arms(arm: Arm, mounts: Mount, contacts: jax.Array, valid: jax.Array, key: jax.Array,
                **kwargs):
    """Which arm takes which of two contacts [2, 3] (valid bool [2]) before a stage.

    Tries both assignments and keeps the one that reaches more valid contacts (ties: the
    smaller summed residual plus 0.1 x the summed distance from each base to its
    contact: the nearer arm, the garment's side, takes a contact both reach). Returns (perm int32 [2]: arm g takes contact perm[g],
    start IKResult with a leading [2] axis (arm g at contact perm[g]), ok bool [2]:
    arm g's contact is valid, reachable and collision-free).
    """
    keys = jax.random.split(key, 4).reshape(2, 2, -1)
    # res[g, c]: arm g reaching contact c.
    res = jax.vmap(lambda m, kk: jax.vmap(lambda c, k1: reach_start(arm, m, c, k1, **kwargs))(
        contacts, kk))(mounts, keys)
    ok = res.reachable & ~res.collides & valid[None, :]
    dist = jnp.linalg.norm(contacts[None, :, :2] - mounts.pos[:, None, :2], axis=-1)  # [g, c]
    near = res.residual + 0.1 * dist
    cost = lambda a, b: (-(ok[0, a].astype(jnp.float32) + ok[1, b]) * 10.0
                         + near[0, a] * valid[a] + near[1, b] * valid[b])
    swap = cost(1, 0) < cost(0, 1)
    perm = jnp.where(swap, jnp.array([1, 0]), jnp.array([0, 1])).astype(jnp.int32)
    start = jax.tree.map(lambda a: jnp.stack([a[0, perm[0]], a[1, perm[1]]]), res)
    return perm, start, jnp.stack([ok[0, perm[0]], ok[1, perm[1]]])
