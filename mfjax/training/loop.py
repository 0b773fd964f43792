"""The host-side step loop both trainers share (`mfjax.training.cvae`, `.contact`).

Each step calls a jit-compiled `step_fn(state, step) -> (state, terms)`; every
`log_every` steps (and at the last) the loss terms are pulled to the host, written as a
metrics line with steps/s and samples/s, checked for a non-finite loss and shown on the
progress bar. The checkpoint manager decides each step whether to save (and is forced
to at the last step and when the time limit is hit, so a stopped run resumes where it
stopped).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping

from mfjax.training.metrics import MetricsWriter, Progress


def run_steps(state: Any, step_fn: Callable[[Any, int], tuple[Any, Mapping[str, Any]]], *,
              start: int, steps: int, batch_size: int, log_every: int,
              metrics: MetricsWriter, ckpt, desc: str, bar_terms: Mapping[str, str],
              progress: bool = True, time_limit_s: float | None = None,
              on_step: Callable[[int, Mapping[str, Any]], None] | None = None) -> Any:
    """Runs steps [start, steps) and returns the last state.

    bar_terms: progress-bar label -> key of `terms` (e.g. {"loss": "loss"}); "loss" must
    be among the terms. time_limit_s: stop (with a checkpoint and a metrics line
    {"event": "stopped", "reason": "time_limit"}) once this many seconds of stepping
    have passed; None runs to `steps`. Raises FloatingPointError on a non-finite loss.
    """
    bar = Progress(start, steps, desc, enable=progress)
    t_start = time.perf_counter()
    t_log, n_log = t_start, 0
    try:
        for step in range(start, steps):
            state, terms = step_fn(state, step)
            done = step + 1
            n_log += 1
            if done % log_every == 0 or done == steps:
                vals = {k: float(v) for k, v in terms.items()}
                now = time.perf_counter()
                sps = n_log / max(now - t_log, 1e-9)
                t_log, n_log = now, 0
                metrics.write({"step": done, **vals, "steps_per_s": sps,
                               "samples_per_s": sps * batch_size})
                if not math.isfinite(vals["loss"]):
                    raise FloatingPointError(f"loss is {vals['loss']} at step {done}")
                bar.update(0, **{label: vals[k] for label, k in bar_terms.items()})
            bar.update(1)
            elapsed = time.perf_counter() - t_start
            out_of_time = time_limit_s is not None and elapsed > time_limit_s
            ckpt.maybe_save(done, state, force=(done == steps) or out_of_time)
            if on_step is not None:
                on_step(done, terms)
            if out_of_time and done < steps:
                metrics.write({"step": done, "event": "stopped", "reason": "time_limit",
                               "time_limit_s": time_limit_s, "elapsed_s": elapsed})
                break
    finally:
        bar.close()
        ckpt.wait()
    return state
