"""The closed loop's settings on the command line: the shipped loop's fields beyond
`LoopConfig`'s defaults, the grasp-round flags `experiments.fold` and `experiments.evaluate`
share, and the `--set FIELD=VALUE` parser of `experiments.evaluate` and
`experiments.bench_fold` (other defaults stay `LoopConfig`'s)."""

from __future__ import annotations

import argparse

# The shipped loop's LoopConfig.replan_tolerance (metres): no execution leaves a plan by a
# kilometre, so each grasp round follows its plan to the plan's end, then plans again.
# Session 41 (one H100, 64 garments a cell) against re-planning every segment: pants
# 183 / 176 of 192 held-out over three draws, 159 / 143 of 192 zero-shot; the tops' seven
# cells 441 / 441 of 448, and an eighth, long-sleeve zero-shot, 64 / 61 on the CPU (see
# LoopConfig.replan_tolerance).
SHIPPED_REPLAN_TOLERANCE = 1000.0


def shipped_loop_fields(fields: dict | None = None) -> dict:
    """The `LoopConfig` fields in which the shipped loop (`experiments.fold`'s default,
    `experiments.evaluate`'s main row, `experiments.bench_fold`) differs from
    `LoopConfig`'s defaults, for a loop whose other fields are `fields` (`LoopConfig`
    keyword arguments; a missing mode, observe or finish_plan is LoopConfig's "full",
    "vertices", False): the tolerance where it applies (mode "full" with fixed vertex
    ids, no finish_plan), else none."""
    fields = fields or {}
    if (fields.get("mode", "full") == "full" and fields.get("observe", "vertices") == "vertices"
            and not fields.get("finish_plan", False)):
        return {"replan_tolerance": SHIPPED_REPLAN_TOLERANCE}
    return {}


def add_grasp_round_flags(p: argparse.ArgumentParser, regrasps_note: str = "") -> None:
    """--regrasps, --regrasp-motion, --regrasp-length and --contact-direction, each
    None unless given (so `LoopConfig`'s default holds). regrasps_note ends --regrasps'
    help (e.g. which of a script's loops it applies to)."""
    p.add_argument("--regrasps", type=int, default=None,
                   help="extra grasp rounds a stage may run while a fresh plan after its "
                        "settle still moves some point more than --regrasp-motion "
                        "(LoopConfig.regrasps; 0: off; default: LoopConfig's)" + regrasps_note)
    p.add_argument("--regrasp-motion", type=float, default=None,
                   help="metres (LoopConfig.regrasp_motion; default: LoopConfig's)")
    p.add_argument("--regrasp-length", type=float, default=None,
                   help="also grasp again above this fraction of the garment's length "
                        "(LoopConfig.regrasp_length; 0: off; default: LoopConfig's)")
    p.add_argument("--contact-direction", choices=("on", "off"), default=None,
                   help="turn each grasp's first segment to the contact model's direction "
                        "(on) or follow the plan's path (off) (LoopConfig.contact_direction; "
                        "default: LoopConfig's)")


def grasp_round_switches(args: argparse.Namespace) -> dict:
    """The `LoopConfig` fields the flags above set: only those given."""
    out = {k: getattr(args, k, None) for k in ("regrasps", "regrasp_motion", "regrasp_length")}
    out = {k: v for k, v in out.items() if v is not None}
    if getattr(args, "contact_direction", None) is not None:
        out["contact_direction"] = args.contact_direction == "on"
    return out


def loop_overrides(pairs) -> dict:
    """`--set FIELD=VALUE` pairs as `LoopConfig` keyword arguments (values parsed as Python
    literals, else kept as strings). Raises ValueError naming a pair that is not
    FIELD=VALUE or whose FIELD is not one of LoopConfig's."""
    import ast
    import dataclasses
    from mfjax.control.closed_loop import LoopConfig
    fields = {f.name for f in dataclasses.fields(LoopConfig)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or key not in fields:
            raise ValueError(f"--set {pair!r}: expected FIELD=VALUE with FIELD one of "
                             f"LoopConfig's fields {sorted(fields)}")
        try:
            out[key] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key] = value.strip()
    return out
