"""Train / evaluate the contact-synthesis CVAE.

  python -m experiments.train_contact --data DIR --workdir DIR [--steps N] [--batch-size B]
  python -m experiments.train_contact --data DIR --workdir DIR --eval-only
  python -m experiments.train_contact --synthetic 400 --workdir DIR   # no dataset needed
  python -m experiments.train_contact --data DIR --workdir DIR --init-from data/checkpoints/contact
      [--model-override '{"heat_sigma": 0.03}']   # a fine-tune may change the loss fields

Runs data-parallel over every local device (batch sharded, parameters replicated);
restarts from the latest checkpoint in --workdir with the same data order. Writes
WORKDIR/config.json, checkpoints/, metrics.jsonl, contact.safetensors + contact.json and
(after training, unless --no-eval) eval.json: the held-out hit rate (a chosen contact
within 3 cm of the oracle grasp point) and direction agreement (cosine >= 0.9), for the
model and for the "w/o MF" ablation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from mfjax.models.pointnet2 import SALevel
from mfjax.training.cli import eval_only_conflict

PRESETS = {
    # ~0.38M parameters (1.5 MB float32): the shipped model.
    "base": {},
    # For tests and CPU smoke runs (N = 256..512).
    "tiny": "tiny",
    # Wider SA levels, MetaFold's trajectory-model sizes for the first level.
    "large": {"sa_levels": (SALevel(512, 0.2, 32, (64, 64, 128)),
                            SALevel(128, 0.4, 32, (128, 128, 256))),
              "global_mlp": (256, 512), "fp_mlps": ((256, 256), (256, 128), (128, 128))},
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    from mfjax.training.cli import add_run_args
    from mfjax.training.contact import ContactTrainConfig
    add_run_args(p, ContactTrainConfig, PRESETS,
                 'JSON dict of ContactConfig fields, e.g. \'{"heat_sigma": 0.1}\'')
    p.add_argument("--synthetic", type=int, default=0,
                   help="train on this many SYNTHETIC records (mfjax.dataset.synthetic) "
                        "instead of --data; a fifth as many, other seed, are the test set")
    p.add_argument("--num-points", type=int, default=2048, help="points per synthetic cloud")
    p.add_argument("--horizon", type=int, default=10, help="frames from P to P'")
    p.add_argument("--start0-prob", type=float, default=0.0,
                   help="probability that a training segment starts at frame 0 (where the "
                        "closed loop chooses contacts); otherwise uniform")
    p.add_argument("--eval-samples", type=int, default=160)
    p.add_argument("--eval-starts", default="0,10",
                   help="segment start frames scored (0: where the closed loop chooses its "
                        "contacts; 10: mid-fold); eval.json also reports each alone")
    p.add_argument("--init-from", help="saved contact model stem (e.g. data/checkpoints/contact) "
                                       "whose parameters and model config start a fresh run "
                                       "(fine-tuning; --model-override may change only the "
                                       "loss fields); ignored when the run resumes")
    p.add_argument("--nms-min-neighbors", type=int,
                   help="default: 10 (MetaFold) scaled by num_points / 2048")
    p.add_argument("--primary-min-motion", type=float,
                   help="evaluation's SelectionConfig.primary_min_motion (default: the closed "
                        "loop's, LoopConfig.contact_primary_motion)")
    return p.parse_args(argv)


def model_config(args):
    from mfjax.models import contact_cvae as cc
    over = json.loads(args.model_override)
    if args.init_from:
        # The saved parameters fix the architecture; the loss's settings may change.
        shape = sorted(set(over) - set(cc.LOSS_FIELDS))
        if shape:
            raise SystemExit(f"train_contact: --init-from takes the architecture from the "
                             f"saved model; --model-override may only set loss fields "
                             f"{list(cc.LOSS_FIELDS)}, not {shape}")
        cfg = cc.contact_config(args.init_from)
    elif PRESETS[args.model] == "tiny":
        cfg = cc.tiny_config(args.num_points)
    else:
        cfg = cc.ContactConfig(**PRESETS[args.model])
    if over:
        cfg = cc.ContactConfig.from_dict({**cfg.to_dict(), **over})
    return cfg


def main(argv=None) -> int:
    args = parse_args(argv)
    if not args.data and not args.synthetic:
        print("one of --data or --synthetic is required", file=sys.stderr)
        return 2
    if not args.workdir:
        print("--workdir is required", file=sys.stderr)
        return 2
    conflict = eval_only_conflict(args, "train_contact", "contact")
    if conflict:
        print(conflict, file=sys.stderr)
        return 2
    from mfjax.models import contact_cvae as cc
    from mfjax.training import contact as tr
    workdir = Path(args.workdir)
    train_recs = test_recs = None
    num_points = args.num_points
    if args.synthetic:
        from mfjax.dataset import synthetic_records
        train_recs = tr.records_from_list(
            synthetic_records(args.synthetic, seed=args.seed, num_points=num_points))
        test_recs = tr.records_from_list(
            synthetic_records(max(24, args.synthetic // 5), seed=args.seed + 1000,
                              num_points=num_points))
    if args.eval_only:
        params, mc = cc.load_contact(workdir / "contact")
    else:
        mc = model_config(args)
        tc = tr.ContactTrainConfig(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr,
            warmup_steps=args.warmup_steps, decay=args.decay, weight_decay=args.weight_decay,
            clip_norm=args.clip_norm, seed=args.seed, save_every=args.save_every,
            log_every=args.log_every, horizon=args.horizon, rotation_deg=args.rotation_deg,
            start0_prob=args.start0_prob)
        limit = None if args.max_minutes is None else 60.0 * args.max_minutes
        state = tr.train(args.data, workdir, mc, tc, records=train_recs,
                         progress=not args.no_progress, time_limit_s=limit,
                         init_from=args.init_from)
        params = state.params
    if args.no_eval:
        return 0
    if test_recs is None:
        test_recs = tr._load_records(args.data, args.eval_split)
    num_points = test_recs["traj"].shape[2]
    from mfjax.control.closed_loop import LoopConfig
    loop = LoopConfig() if args.primary_min_motion is None else LoopConfig(
        contact_primary_motion=args.primary_min_motion)
    over = {} if args.nms_min_neighbors is None else {"nms_min_neighbors": args.nms_min_neighbors}
    sel = loop.validate().selection(num_points, **over)
    res = {}
    for name, abl in (("model", False), ("without_mf", True)):
        res[name] = tr.evaluate(params, mc, records=test_recs, split=args.eval_split,
                                starts=[int(x) for x in args.eval_starts.split(",") if x],
                                num_samples=args.eval_samples, selection=sel,
                                max_records=args.eval_max_records, ablation=abl)
    res["selection"] = dataclasses.asdict(sel)
    (workdir / "eval.json").write_text(json.dumps(res, indent=2))
    print(json.dumps({k: {"overall": res[k]["overall"], "by_start": res[k]["by_start"]}
                      for k in ("model", "without_mf")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
