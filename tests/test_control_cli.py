"""The grasp-round flags fold and evaluate share (`mfjax.control.cli`): given flags reach
LoopConfig, absent ones leave its defaults, and evaluate's open-loop row keeps its own
regrasps=0."""

from experiments import evaluate, fold
from mfjax.control.cli import grasp_round_switches
from mfjax.control.closed_loop import LoopConfig


def test_absent_flags_leave_loopconfigs_defaults():
    args = fold.parse_args(["--instruction", "fold it", "--out", "x"])
    assert grasp_round_switches(args) == {}
    assert evaluate.loop_switches(evaluate.parse_args(["--out", "x"])) == {}


def test_given_flags_set_those_fields_in_both_scripts():
    flags = ["--regrasps", "2", "--regrasp-motion", "0.6", "--regrasp-length", "0.5",
             "--contact-direction", "off"]
    want = {"regrasps": 2, "regrasp_motion": 0.6, "regrasp_length": 0.5,
            "contact_direction": False}
    assert grasp_round_switches(fold.parse_args(["--instruction", "t", "--out", "x"] + flags)) == want
    ev = evaluate.parse_args(["--out", "x"] + flags)
    assert evaluate.loop_switches(ev) == want
    cfg = LoopConfig(**evaluate.loop_switches(ev)).validate()
    assert (cfg.regrasps, cfg.regrasp_length, cfg.contact_direction) == (2, 0.5, False)
    # The open loop's row plans once per stage: --regrasps does not reach it.
    open_row = evaluate.loop_switches(ev, "open_loop")
    assert "regrasps" not in open_row and open_row["regrasp_length"] == 0.5
