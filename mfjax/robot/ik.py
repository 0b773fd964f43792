"""Inverse kinematics of the fingertip in JAX: damped least squares on MJX Jacobians.

Position has priority; the tool axis is pulled towards straight down (a grasp from
above) in the position task's null space, so it never costs position accuracy. Every
iteration is projected onto the joint bounds (the joint limits, or tighter `lower` /
`upper`, e.g. the box a joint speed limit allows from the previous pose); a joint pinned
at a bound that the step pushes further out is frozen for that step (its Jacobian column
dropped), so the other joints make up the motion it cannot. The best iterate is kept: a
solve never ends further from the target than its start. The iteration count is static
(a `fori_loop`), so the solve jit-compiles once and vmaps over targets, arms and garments.
A target is `reachable` when the final position residual is below `tol`, and `collides`
when a link capsule of the solution dips below the table (see `capsules.table_clearance`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfjax.robot.capsules import table_clearance
from mfjax.robot.arm import PARK_Q, Arm, Mount, fingertip_pose

DOWN = (0.0, 0.0, -1.0)


@struct.dataclass
class IKResult:
    """q: float32 [6] joint angles (within limits); position: float32 [3] the fingertip
    there (table frame); residual: float32 [] |target - position|, m; reachable: bool [];
    collides: bool [] (a link capsule below the table); clearance: float32 [] (m, the
    lowest capsule surface above the table)."""

    q: jax.Array
    position: jax.Array
    residual: jax.Array
    reachable: jax.Array
    collides: jax.Array
    clearance: jax.Array


def _pose_and_jacobians(arm, mount, q):
    def f(qq):
        p, r = fingertip_pose(arm, mount, qq)
        v = jnp.concatenate([p, r[:, 2]])
        return v, v

    jac, val = jax.jacfwd(f, has_aux=True)(q)
    return val[:3], val[3:], jac[:3], jac[3:]


def _damped_pinv_step(jac, err, damping):
    """J^T (J J^T + damping^2 I)^-1 err and the damped pseudo-inverse [6, m]."""
    m = jac.shape[0]
    pinv = jac.T @ jnp.linalg.inv(jac @ jac.T + damping**2 * jnp.eye(m, dtype=jac.dtype))
    return pinv @ err, pinv


def solve_ik(arm: Arm, mount: Mount, target: jax.Array, q_init: jax.Array | None = None, *,
             iterations: int = 40, damping: float = 0.02, orient_weight: float = 0.3,
             max_step: float = 0.4, tol: float = 1e-3, table_height: float = 0.0,
             table_margin: float = 0.0, lower: jax.Array | None = None,
             upper: jax.Array | None = None) -> IKResult:
    """Joint angles that put the fingertip at `target` (one arm, one target).

    Args:
      arm, mount: the arm and where it stands.
      target: float32 [3], table frame, metres.
      q_init: float32 [6] start (default `arm.home`); warm-start along a path.
      iterations: static number of damped least-squares steps.
      damping: the DLS damping (m); larger is steadier near singularities, slower.
      orient_weight: gain of the secondary tool-down task (0 disables it); it acts in
        the first 2/3 of the iterations, the rest refine the position alone.
      max_step: rad, largest joint change per iteration (trust region).
      tol: m, a target is reachable if the residual ends below it.
      table_height, table_margin: a solution collides if a table capsule comes closer
        than `table_margin` to the plane z = table_height.
      lower, upper: float32 [6] joint bounds within the joint limits (default the
        limits); the start is clipped into them.
    Returns:
      IKResult (q within the bounds; the iterate nearest the target, the last one
      unless an earlier one was more than 0.1 mm nearer).
    """
    lo = arm.q_lower if lower is None else jnp.maximum(arm.q_lower, lower)
    hi = arm.q_upper if upper is None else jnp.minimum(arm.q_upper, upper)
    hi = jnp.maximum(hi, lo)
    q0 = arm.home if q_init is None else q_init
    q0 = jnp.clip(q0.astype(jnp.float32), lo, hi)
    target = jnp.asarray(target, jnp.float32)
    down = jnp.asarray(DOWN, jnp.float32)

    # The tool-down task runs in the first 2/3 of the iterations only: near the edge of
    # the workspace (and at joint limits, where the step is clipped) the damped null-space
    # projection leaks into the position, and the last iterations remove that leak.
    n_orient = (2 * iterations) // 3

    def body(i, carry):
        q, best_q, best_r = carry
        p, axis, jp, ja = _pose_and_jacobians(arm, mount, q)
        r = jnp.linalg.norm(target - p)
        better = r < best_r
        best_q, best_r = jnp.where(better, q, best_q), jnp.where(better, r, best_r)
        w_o = jnp.where(i < n_orient, orient_weight, 0.0)
        dq1, _ = _damped_pinv_step(jp, target - p, damping)
        # Joints at a bound that the step would push out stay put: drop their columns.
        eps = 1e-6
        free = ~(((q <= lo + eps) & (dq1 < 0)) | ((q >= hi - eps) & (dq1 > 0)))
        jp = jp * free[None, :]
        ja = ja * free[None, :]
        dq1, pinv = _damped_pinv_step(jp, target - p, damping)
        null = jnp.diag(free.astype(q.dtype)) - pinv @ jp
        ja_n = ja @ null
        dq2, _ = _damped_pinv_step(ja_n, w_o * (down - axis) - ja @ dq1, 0.1)
        dq = dq1 + jnp.where(i < n_orient, 1.0, 0.0) * (null @ dq2)
        n = jnp.linalg.norm(dq)
        dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(n, 1e-12))
        return jnp.clip(q + dq, lo, hi), best_q, best_r

    q, best_q, best_r = jax.lax.fori_loop(0, iterations, body, (q0, q0, jnp.asarray(jnp.inf, jnp.float32)))
    pos, _ = fingertip_pose(arm, mount, q)
    res = jnp.linalg.norm(target - pos)
    q = jnp.where(best_r < res - 1e-4, best_q, q)
    pos, _ = fingertip_pose(arm, mount, q)
    res = jnp.linalg.norm(target - pos)
    clear = table_clearance(arm, mount, q, table_height)
    return IKResult(q=q, position=pos, residual=res, reachable=res < tol,
                    collides=clear < table_margin, clearance=clear)


def aimed_starts(arm: Arm, mount: Mount, target: jax.Array) -> jax.Array:
    """Two deterministic IK starts [2, 6] turned towards the target: `arm.home` (tool
    down, fingertip ~0.35 m out) and the folded `PARK_Q` (fingertip ~0.15 m out, high),
    with joint 1 at the target's bearing from the base axis."""
    b = mount.to_base(jnp.asarray(target, jnp.float32))
    yaw = jnp.arctan2(b[1], b[0])
    seeds = jnp.stack([arm.home, jnp.asarray(PARK_Q, jnp.float32)])
    return seeds.at[:, 0].set(yaw)


def solve_ik_multistart(arm: Arm, mount: Mount, target: jax.Array, key: jax.Array,
                        num_starts: int = 4, **kwargs) -> IKResult:
    """`solve_ik` from `arm.home`, the two `aimed_starts` (num_starts >= 3) and random
    starts within the limits (the rest of `num_starts`); returns the best (collision-free
    first, then smallest residual)."""
    lo, hi = arm.q_lower, arm.q_upper
    n_aim = 2 if num_starts >= 3 else 0
    # Random starts in the central part of the range (the +-360 deg joints wrap).
    lo_s, hi_s = jnp.maximum(lo, -jnp.pi), jnp.minimum(hi, jnp.pi)
    rnd = jax.random.uniform(key, (num_starts - 1 - n_aim, lo.shape[0]), minval=lo_s, maxval=hi_s)
    parts = [arm.home[None]] + ([aimed_starts(arm, mount, target)] if n_aim else []) + [rnd]
    starts = jnp.concatenate(parts, axis=0)
    res = jax.vmap(lambda q0: solve_ik(arm, mount, target, q0, **kwargs))(starts)
    score = res.residual + jnp.where(res.collides, 1.0, 0.0)
    i = jnp.argmin(score)
    return jax.tree.map(lambda a: a[i], res)
