"""Records from the closed loop's own states, labelled by the oracle (DAgger-style).

  python -m experiments.gen_dagger --out DIR --category pants --garments 64 --seed 7
      [--stage 1] [--order left,bottom-up] [--resolution 600] [--batch 32]
      [--cvae STEM] [--contact STEM] [--keep-failed]

The closed loop (the shipped models unless --cvae / --contact) folds the first `--stage`
stages of fresh garments of the training distribution (`sample_garments(seed)`), and the
oracle folds the next stage from the state the loop left; each garment gives one record
of that stage (`mfjax.dataset.dagger`). One shard per batch; running the command again
resumes (shards already written are kept). Mix the result into training with
`train_cvae --data GENERATED,DIR`.
"""

from __future__ import annotations

import argparse
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.gen_dagger", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="dataset root to write")
    p.add_argument("--category", required=True)
    p.add_argument("--garments", type=int, default=32)
    p.add_argument("--seed", type=int, default=0, help="garments, observation ids and keys (0..999)")
    p.add_argument("--stage", type=int, default=None,
                   help="index of the stage the oracle folds (default the last)")
    p.add_argument("--order", default=None,
                   help="stage sequence, e.g. 'right,bottom-up' (default the category's)")
    p.add_argument("--resolution", type=int, default=600)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--cvae", default=None, help="CVAE stem (default the shipped one)")
    p.add_argument("--contact", default=None, help="contact-model stem (default the shipped one)")
    p.add_argument("--keep-failed", action="store_true",
                   help="keep records whose last-stage fold the oracle did not finish")
    p.add_argument("--embeddings", default=None,
                   help=".npz of text embeddings (texts, embeddings) instead of MiniLM")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from mfjax.garments.garment import CATEGORIES
    from mfjax.language import stages_for
    if args.category not in CATEGORIES:
        raise SystemExit(f"gen_dagger: unknown --category {args.category!r}; choose from "
                         f"{', '.join(CATEGORIES)}")
    order = [s for s in args.order.split(",") if s] if args.order else None
    try:
        tasks = stages_for(args.category, order)
    except ValueError as e:
        raise SystemExit(f"gen_dagger: {e}")
    stage = len(tasks) - 1 if args.stage is None else args.stage
    if not 1 <= stage < len(tasks):
        raise SystemExit(f"gen_dagger: --stage must be in 1..{len(tasks) - 1} for {tasks} "
                         f"(stage 0 starts at rest, as the generator's records do)")
    if args.garments < 1 or args.batch < 1:
        raise SystemExit("gen_dagger: --garments and --batch must be >= 1")
    from mfjax.dataset import dagger
    try:
        ids = dagger.garment_ids(args.category, args.seed, args.garments)
    except ValueError as e:
        raise SystemExit(f"gen_dagger: {e}")

    from mfjax.control import episode
    from mfjax.control.cli import shipped_loop_fields
    from mfjax.dataset.writer import ShardWriter
    from mfjax.garments import sample_garments
    from mfjax.training.cvae import EmbeddingTable

    planner = episode.load_planner(args.cvae, args.contact)
    encoder = EmbeddingTable(args.embeddings) if args.embeddings else None
    garments = sample_garments(args.seed, args.category, args.garments, resolution=args.resolution)
    config = {"kind": "dagger", "category": args.category, "garments": args.garments,
              "seed": args.seed, "task_ids": list(tasks), "stage": stage,
              "resolution": args.resolution, "batch": args.batch, "cvae": args.cvae or "shipped",
              "contact": args.contact or "shipped", "keep_failed": bool(args.keep_failed),
              "num_points": planner.cvae_config.num_points,
              "loop_overrides": shipped_loop_fields()}
    writer = ShardWriter(args.out, config)
    shards = range(0, args.garments, args.batch)
    t0 = time.time()
    total = {}
    for k, s in enumerate(shards):
        if writer.done(k):
            print(f"shard {k}: already written", file=sys.stderr)
            continue
        chunk = garments[s:s + args.batch]
        rel = dagger.relabel_stage(planner, chunk, stage, args.seed + s, order=order,
                                   encoder=encoder)
        records, stats = dagger.stage_records(chunk, rel, args.seed, planner.cvae_config.num_points,
                                              ids[s:s + args.batch], keep_failed=args.keep_failed,
                                              index_offset=s)
        for key, v in stats.items():
            total[key] = total.get(key, 0) + v
        if not records:
            raise SystemExit(f"gen_dagger: shard {k} kept no record ({stats})")
        writer.write(k, records)
        print(f"shard {k}: {stats} ({time.time() - t0:.0f} s)", file=sys.stderr)
    manifest = writer.finalize(len(shards))
    print(f"gen_dagger: {manifest['num_records']} records of {tasks[stage]} in "
          f"{args.out} ({manifest['num_records_per_split']}; this run: {total}; "
          f"{time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
