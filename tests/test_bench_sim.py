"""experiments.bench_sim's kernel breakdown (--profile) and the benchmarks' flags."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench_sim import kernel_summary, profile_run


def test_kernel_summary_against_a_direct_count():
  rng = np.random.default_rng(0)
  meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
          {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
  events, want, want_n = [], collections.Counter(), collections.Counter()
  for _ in range(300):
    pid, name, dur = int(rng.integers(1, 3)), f"fusion.{rng.integers(0, 7)}", float(rng.uniform(1, 50))
    events.append({"ph": "X", "pid": pid, "name": name, "dur": dur, "ts": 0})
    if pid == 1:
      want[name] += dur
      want_n[name] += 1
  events.append({"ph": "i", "pid": 1, "name": "marker", "ts": 0})  # not a complete event
  got = kernel_summary(meta + events, top=3)
  assert got["launches"] == sum(want_n.values())
  assert abs(got["device_ms"] - sum(want.values()) / 1e3) < 1e-3
  assert [k[0] for k in got["kernels"]] == [n for n, _ in want.most_common(3)]
  for name, ms, n in got["kernels"]:
    assert abs(ms - want[name] / 1e3) < 1e-3 and n == want_n[name]


def test_profile_run_reads_the_trace_it_wrote(tmp_path):
  f = jax.jit(lambda x: jnp.sin(x) @ x.T).lower(jnp.ones((64, 64))).compile()
  out = profile_run(f, (jnp.ones((64, 64)),), str(tmp_path / "trace"))
  assert set(out) == {"device_ms", "launches", "kernels"}
  # The CPU backend's ops run on host threads, which the summary leaves out.
  if jax.default_backend() == "cpu":
    assert out["launches"] == 0
  else:
    assert out["launches"] > 0 and out["device_ms"] > 0


def test_loop_overrides_parse_and_refuse_unknown_fields():
  from mfjax.control.cli import loop_overrides
  from mfjax.control.closed_loop import LoopConfig
  over = loop_overrides(["replan_frames=10", "contact_direction=False", "mode=open_loop",
                         "regrasp_length=0.8"])
  assert over == {"replan_frames": 10, "contact_direction": False, "mode": "open_loop",
                  "regrasp_length": 0.8}
  assert LoopConfig(**{k: v for k, v in over.items() if k != "mode"}).replan_frames == 10
  with pytest.raises(ValueError, match="not_a_field"):
    loop_overrides(["not_a_field=1"])
  with pytest.raises(ValueError, match="FIELD=VALUE"):
    loop_overrides(["replan_frames"])
  from experiments import bench_fold
  with pytest.raises(SystemExit, match="not_a_field"):  # the script's refusal names it
    bench_fold.main(["--category", "pants", "--set", "not_a_field=1"])


def test_bench_sim_refuses_mujoco_comparison_with_one_setting():
  from experiments import bench_sim
  with pytest.raises(SystemExit):
    bench_sim.main(["--vs-mujoco", "--self-collision", "on"])


def test_compile_cache_flag_keeps_compilations_on_disk(tmp_path):
  """`--compile-cache DIR` (gen_data, bench_gen, bench_fold, evaluate): a compiled program
  lands in DIR. In a subprocess: the suite's own cache setting is process-wide."""
  import subprocess
  import sys
  from experiments import bench_fold, evaluate
  assert bench_fold.parse_args(["--compile-cache", "d"]).compile_cache == "d"
  assert evaluate.parse_args(["--out", "o", "--compile-cache", "d"]).compile_cache == "d"
  code = ("import sys; from experiments.gen_data import use_compile_cache; "
          "use_compile_cache(sys.argv[1]); import jax, jax.numpy as jnp; "
          "print(jax.jit(lambda x: jnp.sin(x) * 2 + 1)(jnp.arange(5.0)).sum())")
  cache = tmp_path / "xla"
  subprocess.run([sys.executable, "-c", code, str(cache)], check=True, capture_output=True)
  assert any(cache.iterdir()), "no compilation was written to the cache directory"


def test_deterministic_flag_asks_xla_for_deterministic_gpu_ops():
  """`--deterministic` (bench_fold, evaluate, compare_loops): XLA_FLAGS gains the flag
  once, keeps what it held, and JAX starts with it. In a subprocess, because XLA reads its
  flags when the backend starts; here, where it has started, the call is refused."""
  import os
  import subprocess
  import sys
  from experiments import bench_fold, compare_loops, evaluate
  from experiments.gen_data import DETERMINISTIC_OPS_FLAG, use_deterministic_ops
  assert bench_fold.parse_args(["--deterministic"]).deterministic
  assert not bench_fold.parse_args([]).deterministic
  assert evaluate.parse_args(["--out", "o", "--deterministic"]).deterministic
  assert compare_loops.parse_args(["--out", "o", "--category", "pants", "--deterministic"]).deterministic
  import jax.numpy as jnp
  jnp.ones(1).block_until_ready()  # the backend has started in this process
  before = os.environ.get("XLA_FLAGS")
  use_deterministic_ops(False)  # off: nothing asked, nothing refused
  assert os.environ.get("XLA_FLAGS") == before
  with pytest.raises(RuntimeError, match="before JAX's first computation"):
    use_deterministic_ops(True)
  assert os.environ.get("XLA_FLAGS") == before
  code = ("import os; from experiments.gen_data import use_deterministic_ops; "
          "use_deterministic_ops(True); use_deterministic_ops(True); import jax.numpy as jnp; "
          "print(float(jnp.arange(4.0).sum())); print(os.environ['XLA_FLAGS'])")
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
  out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                       text=True, env=env).stdout.splitlines()
  assert out[0] == "6.0"
  assert out[1].split() == ["--xla_force_host_platform_device_count=1", DETERMINISTIC_OPS_FLAG]
