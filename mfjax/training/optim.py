"""AdamW with linear warm-up, cosine or step decay, and global-norm gradient clipping."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import optax


class TrainState(flax.struct.PyTreeNode):
    """What a training loop carries (the trajectory CVAE's and the contact model's)."""

    step: jax.Array        # int32 [], steps taken
    params: Any
    opt_state: Any


def make_schedule(lr: float, total_steps: int, warmup_steps: int = 0,
                  decay: str = "cosine", final_fraction: float = 0.01,
                  step_every: int | None = None, step_factor: float = 0.1) -> optax.Schedule:
    """Learning rate per step.

    decay: "cosine" (to lr * final_fraction at total_steps), "step" (× step_factor every
      `step_every` steps after the warm-up; MetaFold used ×0.1 every 40 of 200 epochs), or
      "constant".
    """
    if lr <= 0 or total_steps < 1 or warmup_steps < 0:
        raise ValueError(f"bad schedule: lr={lr}, total_steps={total_steps}, "
                         f"warmup_steps={warmup_steps}")
    warm = optax.linear_schedule(0.0, lr, max(warmup_steps, 1))
    rest = max(total_steps - warmup_steps, 1)
    if decay == "cosine":
        after = optax.cosine_decay_schedule(lr, rest, alpha=final_fraction)
    elif decay == "step":
        every = step_every or max(rest // 5, 1)
        after = optax.exponential_decay(lr, every, step_factor, staircase=True)
    elif decay == "constant":
        after = optax.constant_schedule(lr)
    else:
        raise ValueError(f"decay must be 'cosine', 'step' or 'constant', got {decay!r}")
    if warmup_steps == 0:
        return after
    return optax.join_schedules([warm, after], [warmup_steps])


def make_optimizer(lr: float, total_steps: int, warmup_steps: int = 0,
                   weight_decay: float = 0.01, clip_norm: float | None = 5.0,
                   decay: str = "cosine", **schedule_kw) -> optax.GradientTransformation:
    """optax chain: clip_by_global_norm(clip_norm) -> adamw(schedule, weight_decay)."""
    sched = make_schedule(lr, total_steps, warmup_steps, decay, **schedule_kw)
    parts = [optax.clip_by_global_norm(clip_norm)] if clip_norm else []
    parts.append(optax.adamw(sched, weight_decay=weight_decay))
    return optax.chain(*parts)
