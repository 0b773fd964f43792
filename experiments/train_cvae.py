"""Train / evaluate the trajectory CVAE.

  python -m experiments.train_cvae --data DIR --workdir DIR [--steps N] [--batch-size B]
  python -m experiments.train_cvae --data DIR --workdir DIR --eval-only
  python -m experiments.train_cvae --export-embeddings FILE.npz   # for machines without
                                                                  # the MiniLM weights

Runs data-parallel over every local device (batch sharded, parameters replicated);
restarts from the latest checkpoint in --workdir with the same data order. Writes
WORKDIR/config.json, checkpoints/, metrics.jsonl, cvae.safetensors + cvae.json and (after
training, unless --no-eval) eval.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from mfjax.models.pointnet2 import SALevel
from mfjax.training.cli import eval_only_conflict
from mfjax.models.trajectory_cvae import CVAEConfig

PRESETS = {
    # ~2.8M parameters (11 MB float32): the shipped model.
    "base": CVAEConfig(),
    "small": CVAEConfig(d_model=128, enc_layers=2, dec_layers=2, latent_dim=32,
                        head_mlp=(128, 128)),
    # Attention across all 2048 points instead of 512 tokens.
    "base-allpoints": CVAEConfig(num_tokens=0),
    # For tests and CPU smoke runs (N = 128).
    "tiny": CVAEConfig(num_points=128, lang_dim=16, latent_dim=8, d_model=32, num_heads=2,
                       enc_layers=1, dec_layers=1, num_tokens=32,
                       sa_levels=(SALevel(32, 0.3, 8, (16, 32)), SALevel(8, 0.6, 8, (32, 32))),
                       global_mlp=(32, 32), fp_mlps=((32,), (32,), (32,)), head_mlp=(32,)),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    from mfjax.training.cli import add_run_args
    from mfjax.training.cvae import TrainConfig
    add_run_args(p, TrainConfig, PRESETS,
                 'JSON dict of CVAEConfig fields, e.g. \'{"dtype": "bfloat16"}\'')
    p.add_argument("--beta", type=float, default=0.01, help="KL weight")
    p.add_argument("--chamfer-weight", type=float, default=0.0)
    p.add_argument("--motion-weight", type=float, default=0.0,
                   help="weight each point's error by 1 + this x its final motion / the "
                        "largest (mean 1); 0: the plain mean")
    p.add_argument("--no-augment", action="store_true", help="turn every augmentation off")
    p.add_argument("--camera-prob", type=float, default=TrainConfig.camera_prob,
                   help="augmentation: probability of training on the top-down camera's view "
                        "of the observation (hidden points replaced, depth noise)")
    p.add_argument("--no-paraphrase", action="store_true",
                   help="train on each record's own text only")
    p.add_argument("--embeddings", help=".npz of precomputed text embeddings (texts, "
                                        "embeddings); default: MiniLM")
    p.add_argument("--export-embeddings", help="write the embeddings of every seen and "
                                               "unseen phrasing (+ --data texts) and exit")
    p.add_argument("--eval-z-scale", type=float, default=1.0)
    p.add_argument("--export-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--init-from", help="saved CVAE stem (e.g. data/checkpoints/cvae) whose "
                                       "parameters and model config start a fresh run "
                                       "(fine-tuning); ignored when the run resumes")
    return p.parse_args(argv)


def model_config(args) -> CVAEConfig:
    if args.init_from:
        from mfjax.models import checkpoint as model_ckpt
        if json.loads(args.model_override):
            raise SystemExit("train_cvae: --init-from takes the model config from the saved "
                             "CVAE; drop --model-override")
        return model_ckpt.cvae_config(args.init_from)
    cfg = PRESETS[args.model]
    over = json.loads(args.model_override)
    if over:
        d = cfg.to_dict()
        d.update(over)
        cfg = CVAEConfig.from_dict(d)
    return cfg


def train_config(args):
    from mfjax.training.cvae import TrainConfig
    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                     warmup_steps=args.warmup_steps, decay=args.decay,
                     weight_decay=args.weight_decay, clip_norm=args.clip_norm,
                     beta_kl=args.beta, chamfer_weight=args.chamfer_weight, seed=args.seed,
                     save_every=args.save_every, log_every=args.log_every,
                     rotation_deg=args.rotation_deg, paraphrase=not args.no_paraphrase,
                     camera_prob=args.camera_prob, motion_weight=args.motion_weight)
    if args.no_augment:
        tc = dataclasses.replace(tc, start_frame_prob=0.0, occlusion_prob=0.0,
                                 rotation_deg=0.0, height_scale=(1.0, 1.0), camera_prob=0.0)
    return tc


def export_embeddings(path: str, data: str | None) -> None:
    from mfjax.language import TASK_IDS, all_phrasings
    from mfjax.training.cvae import default_text_encoder
    texts = [t for task in TASK_IDS for split in ("seen", "unseen")
             for t in all_phrasings(task, split)]
    if data:
        from mfjax.dataset import TrajectoryDataset
        texts += TrajectoryDataset(data, "all").text.tolist()
    texts = list(dict.fromkeys(texts))
    enc = default_text_encoder()
    emb = np.asarray(enc.encode(texts), np.float32)
    np.savez_compressed(path, texts=np.asarray(texts), embeddings=emb)
    print(json.dumps({"wrote": path, "texts": len(texts), "dim": emb.shape[1],
                      "encoder": enc.name}))


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.export_embeddings:
        export_embeddings(args.export_embeddings, args.data)
        return 0
    if not args.data or not args.workdir:
        print("--data and --workdir are required", file=sys.stderr)
        return 2
    conflict = eval_only_conflict(args, "train_cvae", "cvae")
    if conflict:
        print(conflict, file=sys.stderr)
        return 2
    from mfjax.models import checkpoint as model_ckpt
    from mfjax.training import cvae
    encoder = cvae.default_text_encoder(args.embeddings)
    workdir = Path(args.workdir)
    if args.eval_only:
        params, mc = model_ckpt.load_cvae(workdir / "cvae")
    else:
        mc = model_config(args)
        state = cvae.train(args.data, workdir, mc, train_config(args), encoder=encoder,
                           progress=not args.no_progress,
                           max_seconds=None if args.max_minutes is None else 60 * args.max_minutes,
                           init_from=args.init_from)
        params = state.params
        if args.export_dtype != "float32":
            model_ckpt.save_params(workdir / f"cvae_{args.export_dtype}", params, mc,
                                   dtype=args.export_dtype,
                                   metadata={"steps": int(state.step)})
    if args.no_eval:
        return 0
    res = cvae.evaluate(params, mc, args.data, encoder, split=args.eval_split,
                        z_scale=args.eval_z_scale, max_records=args.eval_max_records)
    (workdir / "eval.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res["overall"] | {"by_phrasing": res["by_phrasing"],
                                        "still_baseline": res["still_baseline"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
