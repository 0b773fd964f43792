"""The command-line options every training script shares (train_cvae, train_contact).

Defaults come from the script's train-config dataclass, so the CLI and the library agree
on one set of numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Iterable


def data_roots_arg(text: str) -> str | list[str]:
    """--data's value: one dataset root, or several joined by commas (a list)."""
    roots = [t.strip() for t in text.split(",") if t.strip()]
    if not roots:
        raise argparse.ArgumentTypeError(f"no dataset root in {text!r}")
    return roots[0] if len(roots) == 1 else roots


def eval_only_conflict(args: argparse.Namespace, prog: str, stem: str) -> str | None:
    """The refusal message when `--eval-only` comes with `--init-from` (eval-only scores the
    model saved in --workdir under `stem`; the start checkpoint would be ignored), else None."""
    if not (args.eval_only and getattr(args, "init_from", None)):
        return None
    model = f"{args.workdir}/{stem}"
    return (f"{prog}: --eval-only evaluates the model in --workdir ({model}); --init-from is "
            f"for training; it reads {model}.json and .safetensors")


def add_run_args(p: argparse.ArgumentParser, config_cls: type, presets: Iterable[str],
                 model_help: str) -> None:
    """Adds data/run/optimiser/bookkeeping/evaluation options to `p`.

    config_cls: a dataclass with fields steps, batch_size, lr, warmup_steps, decay,
      weight_decay, clip_norm, seed, save_every, log_every, rotation_deg (their defaults
      become the options' defaults).
    """
    d = {f.name: f.default for f in dataclasses.fields(config_cls)}
    p.add_argument("--data", type=data_roots_arg,
                   help="dataset root (mfjax.dataset format), or several joined by commas "
                        "(DIR1,DIR2: their records are concatenated, each keeping its split)")
    p.add_argument("--workdir", help="run directory (checkpoints, metrics, config)")
    p.add_argument("--steps", type=int, default=d["steps"])
    p.add_argument("--batch-size", type=int, default=d["batch_size"], help="global batch size")
    p.add_argument("--lr", type=float, default=d["lr"])
    p.add_argument("--warmup-steps", type=int, default=d["warmup_steps"])
    p.add_argument("--decay", default=d["decay"], choices=["cosine", "step", "constant"])
    p.add_argument("--weight-decay", type=float, default=d["weight_decay"])
    p.add_argument("--clip-norm", type=float, default=d["clip_norm"])
    p.add_argument("--rotation-deg", type=float, default=d["rotation_deg"],
                   help="augmentation: rotation about the vertical up to +-this")
    p.add_argument("--seed", type=int, default=d["seed"])
    p.add_argument("--save-every", type=int, default=d["save_every"])
    p.add_argument("--log-every", type=int, default=d["log_every"])
    p.add_argument("--model", default="base", choices=sorted(presets))
    p.add_argument("--model-override", default="{}", help=model_help)
    p.add_argument("--max-minutes", "--time-limit-min", dest="max_minutes", type=float,
                   help="stop (checkpoint, export, evaluate) after this much training time; "
                        "running the command again resumes")
    p.add_argument("--eval-only", action="store_true")
    p.add_argument("--no-eval", action="store_true")
    p.add_argument("--eval-split", default="test")
    p.add_argument("--eval-max-records", type=int)
    p.add_argument("--no-progress", action="store_true")
