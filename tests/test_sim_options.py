"""The simulator's named choices: one list for SimParams and every script's flags."""

import subprocess
import sys
from pathlib import Path

import pytest

from experiments import bench_fold, evaluate, gen_data
from mfjax import sim
from mfjax.sim_options import STRETCH_KERNELS, STRETCH_SOLVERS


def test_scripts_parse_without_importing_jax():
    # the parsers take their choices from mfjax.sim_options, which must stay jax-free
    code = ("import sys, experiments.evaluate, experiments.gen_data, experiments.bench_fold, "
            "experiments.fold; sys.exit(1 if 'jax' in sys.modules else 0)")
    repo = Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=repo).returncode == 0


@pytest.mark.parametrize("kernel", STRETCH_KERNELS)
def test_every_kernel_the_simulator_takes_is_a_choice_of_every_script(kernel):
    sim.SimParams(stretch_kernel=kernel).validate()
    assert evaluate.parse_args(["--out", "o", "--stretch-kernel", kernel]).stretch_kernel == kernel
    assert gen_data.parse_args(["--out", "o", "--stretch-kernel", kernel]).stretch_kernel == kernel
    assert bench_fold.parse_args(["--stretch-kernel", kernel]).stretch_kernel == kernel


@pytest.mark.parametrize("solver", STRETCH_SOLVERS)
def test_every_solver_is_a_choice_of_bench_fold(solver):
    sim.SimParams(stretch_solver=solver).validate()
    assert bench_fold.parse_args(["--stretch-solver", solver]).stretch_solver == solver


def test_a_name_outside_the_lists_is_refused_by_the_parsers_and_the_simulator():
    with pytest.raises(ValueError, match="stretch_kernel"):
        sim.SimParams(stretch_kernel="triton").validate()
    with pytest.raises(ValueError, match="stretch_solver"):
        sim.SimParams(stretch_solver="sor").validate()
    for parse, argv in ((evaluate.parse_args, ["--out", "o"]), (gen_data.parse_args, ["--out", "o"]),
                        (bench_fold.parse_args, [])):
        with pytest.raises(SystemExit):
            parse([*argv, "--stretch-kernel", "triton"])
