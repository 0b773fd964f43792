"""Generate the folding dataset with the heuristic oracle, or validate one.

  python -m experiments.gen_data --out DIR [--garments-per-category N] [--seed S] [--batch B]
  python -m experiments.gen_data --validate DIR

Default: MetaFold's 1210 garments in its proportions (666 no-sleeve, 121 short-sleeve,
146 long-sleeve, 277 pants), every stage of the default and the mirrored/reordered fold
sequences. A killed run started again with the same arguments resumes where it stopped;
the same seed gives byte-identical shards. Uses every local device (the garment batch is
sharded over them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.gen_data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="dataset directory (created; resumed if it exists)")
    p.add_argument("--validate", metavar="DIR", help="check a dataset and exit 0 only if sound")
    p.add_argument("--garments-per-category", type=int, default=None,
                   help="garments of each category (default: the paper's 666/121/146/277)")
    p.add_argument("--categories", default="no-sleeve,short-sleeve,long-sleeve,pants")
    p.add_argument("--resolution", type=int, default=2000, help="target vertices per garment")
    p.add_argument("--batch", type=int, default=16, help="garments per jit(vmap) call / shard")
    p.add_argument("--variants", choices=("all", "default"), default="all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-every", type=int, default=5,
                   help="garment id divisible by this goes to the test split")
    p.add_argument("--max-shards", type=int, default=None,
                   help="stop after this many new shards (for benchmarks; no manifest)")
    return p.parse_args(argv)


def validate(path: str) -> int:
    from mfjax.dataset import validate_dataset
    problems = validate_dataset(path)
    if problems:
        for pr in problems:
            print(f"problem: {pr}")
        print(f"{path}: {len(problems)} problem(s)")
        return 1
    from mfjax.dataset import load_manifest
    m = load_manifest(path)
    print(json.dumps({"dataset": path, "sound": True, "num_records": m["num_records"],
                      "num_records_per_split": m.get("num_records_per_split")}))
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.validate:
        return validate(args.validate)
    if not args.out:
        print("gen_data: give --out DIR (or --validate DIR)", file=sys.stderr)
        return 2
    import jax
    from tqdm import tqdm

    from mfjax.dataset import ShardWriter, SplitRule
    from mfjax.folding import generate as gen
    from mfjax.garments.garment import CATEGORIES

    cats = [c.strip() for c in args.categories.split(",") if c.strip()]
    for c in cats:
        if c not in CATEGORIES:
            print(f"gen_data: unknown category {c!r}; expected {CATEGORIES}", file=sys.stderr)
            return 2
    if args.garments_per_category is None:
        garments = {c: gen.PAPER_GARMENTS[c] for c in cats}
    else:
        garments = {c: args.garments_per_category for c in cats}
    config = gen.GenConfig(garments=garments, resolution=args.resolution, batch=args.batch,
                           variants=args.variants, seed=args.seed, test_every=args.test_every)
    shards = gen.plan_shards(config)
    writer = ShardWriter(args.out, config.to_json(), SplitRule(modulus=args.test_every))
    todo = [s for s in shards if not writer.done(s.index)]
    total = gen.num_trajectories(config)
    done_traj = total - sum(len(s.sequence) * len(s.garment_indices) for s in todo)
    print(json.dumps({"out": args.out, "shards": len(shards), "to_do": len(todo),
                      "trajectories": total, "devices": [str(d) for d in jax.local_devices()]}),
          flush=True)
    params = {c: gen.garment_params(config, c) for c in cats}
    t0 = time.time()
    made = 0
    with tqdm(total=total, initial=done_traj, unit="traj", dynamic_ncols=True) as bar:
        for n, spec in enumerate(todo):
            if args.max_shards is not None and n >= args.max_shards:
                break
            records = gen.generate_shard(config, spec, params[spec.category])
            writer.write(spec.index, records)
            made += len(records)
            bar.update(len(records))
            bar.set_postfix(traj_per_s=f"{made / (time.time() - t0):.2f}")
    if args.max_shards is not None and len(todo) > args.max_shards:
        print(json.dumps({"stopped_after_shards": args.max_shards, "trajectories": made,
                          "seconds": round(time.time() - t0, 1)}))
        return 0
    manifest = writer.finalize(len(shards))
    print(json.dumps({"out": args.out, "num_records": manifest["num_records"],
                      "num_records_per_split": manifest.get("num_records_per_split"),
                      "seconds": round(time.time() - t0, 1),
                      "trajectories_per_s": round(made / max(time.time() - t0, 1e-9), 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
