"""The trainers' shared step loop (`mfjax.training.loop.run_steps`) with a real checkpoint
manager and metrics file, on a step function whose result is known in closed form."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.training.checkpoint import CheckpointManager
from mfjax.training.loop import run_steps
from mfjax.training.metrics import MetricsWriter


def _add_step(state, step):
    """state["x"] += step + 1, so after steps [0, n) x = n (n + 1) / 2."""
    x = state["x"] + (step + 1)
    return {"x": x}, {"loss": x * 0.5, "other": jnp.float32(step)}


def _run(tmp_path, start, state, steps, **kw):
    ckpt = CheckpointManager(tmp_path, save_every=kw.pop("save_every", 4))
    metrics = MetricsWriter(tmp_path / "metrics.jsonl")
    out = run_steps(state, _add_step, start=start, steps=steps, batch_size=8, log_every=3,
                    metrics=metrics, ckpt=ckpt, desc="t", bar_terms={"loss": "loss"},
                    progress=False, **kw)
    return out, ckpt, metrics


def test_runs_every_step_logs_on_schedule_and_saves_the_last(tmp_path):
    seen = []
    out, ckpt, metrics = _run(tmp_path, 0, {"x": jnp.float32(0)}, 7,
                              on_step=lambda done, terms: seen.append(done))
    assert float(out["x"]) == 7 * 8 / 2
    assert seen == list(range(1, 8))
    logs = metrics.read()
    assert [r["step"] for r in logs] == [3, 6, 7]  # every log_every and the last
    assert logs[-1]["loss"] == pytest.approx(14.0) and logs[-1]["other"] == 6.0
    assert all(r["samples_per_s"] == pytest.approx(8 * r["steps_per_s"]) for r in logs)
    assert ckpt.latest_step() == 7
    restored, step = ckpt.restore({"x": jnp.float32(0)})
    assert step == 7 and float(restored["x"]) == 28.0


def test_time_limit_stops_after_one_step_and_a_resume_finishes_the_same(tmp_path):
    out, ckpt, metrics = _run(tmp_path, 0, {"x": jnp.float32(0)}, 5, time_limit_s=0.0)
    assert float(out["x"]) == 1.0
    assert ckpt.latest_step() == 1  # forced save although save_every is 4
    last = metrics.read()[-1]
    assert last["event"] == "stopped" and last["reason"] == "time_limit"
    assert last["step"] == 1 and last["time_limit_s"] == 0.0
    state, start = ckpt.restore({"x": jnp.float32(0)})
    out, ckpt, _ = _run(tmp_path, start, state, 5)
    assert float(out["x"]) == 15.0 and ckpt.latest_step() == 5


def test_a_limit_hit_at_the_last_step_writes_no_stop_line(tmp_path):
    _, _, metrics = _run(tmp_path, 0, {"x": jnp.float32(0)}, 1, time_limit_s=0.0)
    assert [r.get("event") for r in metrics.read()] == [None]


def test_a_non_finite_loss_raises_and_names_the_step(tmp_path):
    def nan_at_3(state, step):
        loss = math.nan if step == 2 else 1.0
        return state, {"loss": np.float32(loss)}
    ckpt = CheckpointManager(tmp_path, save_every=100)
    with pytest.raises(FloatingPointError, match="at step 3"):
        run_steps({"x": jnp.float32(0)}, nan_at_3, start=0, steps=10, batch_size=1,
                  log_every=3, metrics=MetricsWriter(tmp_path / "m.jsonl"), ckpt=ckpt,
                  desc="t", bar_terms={}, progress=False)
