"""Settings for the whole test session: compile faster, and compile each program once.

Most of the suite's time is XLA compiling small programs on the CPU (one no-sleeve
closed loop at 300 vertices: 19 s of XLA compilation and 8 s of tracing against about 8 s
of running). Three settings cut it; the programs stay the same, their rounding not quite:

- LLVM's backend optimisation at level 0 (`--xla_backend_optimization_level=0`): the
  generated CPU code is slower, which the suite's small garments barely notice (the one
  long MJX rollout, in tests/test_robot.py, asks for level 2 through its jit's
  `compiler_options`). XLA's own HLO passes still run. Rounding differs from level 2
  (multiply-adds are not contracted into FMAs, for one): 0.1 % on the first loss of a
  small training run. So a test that compares numbers with a subprocess passes these
  flags on (XLA_FLAGS is appended to, not replaced), and a reference value the tests
  compare with must hold under both levels (they do, with the shipped tolerances).
- XLA:CPU's older loop emitters for fusions (`--xla_cpu_use_fusion_emitters=false`) in
  place of the MLIR fusion emitters: a fifth less backend compile time (the small test
  loop's XLA compilation 23.8 -> 18.3 s; `evaluate --quick`'s fixture 195 -> 157 s, both
  on the 2-core CPU), with its own rounding again.
- JAX's persistent compilation cache, one directory shared by the xdist workers: a
  program that several test files compile (the same closed loop, the same oracle) is
  compiled once. It lives in `.pytest_cache/`, so a second local run reuses it; a clean
  clone (CI) starts empty. The cache is keyed by the program, JAX's version and the flags.

`MFJAX_TEST_FAST_COMPILE=0` turns all three off (for timing tests against a normal build).
A jaxlib that does not know the two XLA flags (one subprocess checks) runs without them.
"""

import os
import subprocess
import sys

_FAST_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")


def _xla_accepts(flags: str) -> bool:
    """Whether this jaxlib starts with `flags` in XLA_FLAGS. An unknown flag ends the
    process at the back end's start with status 1, and pytest's capture hides XLA's
    message: on the GPU machine's jaxlib 0.11.2 the suite ended so before any test, and
    ran with these flags off. One check in a subprocess; the xdist workers inherit its
    answer through the environment."""
    known = os.environ.get("MFJAX_TEST_XLA_FLAGS_OK")
    if known is not None:
        return known == "1"
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
    ok = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env,
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode == 0
    os.environ["MFJAX_TEST_XLA_FLAGS_OK"] = "1" if ok else "0"
    return ok


if os.environ.get("MFJAX_TEST_FAST_COMPILE", "1") != "0":
    missing = [f for f in _FAST_FLAGS if f.split("=")[0] not in os.environ.get("XLA_FLAGS", "")]
    if missing and _xla_accepts(" ".join(missing)):
        os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *missing]).strip()
    elif missing:
        print("tests/conftest.py: this jaxlib rejects XLA_FLAGS " + " ".join(missing)
              + "; compiling with its defaults", file=sys.stderr)
    import jax

    _cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          ".pytest_cache", "mfjax-xla")
    try:
        os.makedirs(_cache, exist_ok=True)
    except OSError:  # a read-only checkout: compile without the cache
        _cache = None
    if _cache is not None:
        jax.config.update("jax_compilation_cache_dir", _cache)
        # Small programs compile in well under a second; caching them costs more than it saves.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
