"""The main job of `make demo`: fold a T-shirt from an instruction on the CPU with the
shipped checkpoints, and draw one garment of each category.

    python -m experiments.demo --out demo_out [--seed 0] [--resolution 1200]

Writes DIR/fold/fold.gif, DIR/fold/final.png, DIR/fold/metrics.json (see
`experiments.fold`) and DIR/garments/<category>.png + grid.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

INSTRUCTION = "fold the left sleeve first, then the right, then bottom up"


def render_garments(out: str, seed: int, per_category: int) -> list[str]:
    from mfjax import render
    from mfjax.garments import CATEGORIES, sample_garments

    os.makedirs(out, exist_ok=True)
    written, grid = [], []
    for cat in CATEGORIES:
        g = sample_garments(seed, cat, 1)[0]
        written.append(render.render_garment(g, os.path.join(out, f"{cat}.png")))
        print(f"{cat:13s} {g.name:24s} V={g.num_vertices} F={g.num_faces} -> {written[-1]}")
        grid += sample_garments(seed + 1, cat, per_category, resolution=1200)
    written.append(render.render_grid(grid, os.path.join(out, "grid.png"),
                                      ncols=max(1, per_category // 2), keypoints=True))
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resolution", type=int, default=1200, help="vertices of the folded T-shirt")
    ap.add_argument("--per-category", type=int, default=8, help="garments per category in the grid")
    ap.add_argument("--instruction", default=INSTRUCTION)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "demo_config.json"), "w") as f:
        json.dump(vars(args), f, indent=2)
    t0 = time.time()
    from experiments import fold
    rc = fold.main(["--category", "short-sleeve", "--instruction", args.instruction,
                    "--seed", str(args.seed), "--resolution", str(args.resolution),
                    "--out", os.path.join(args.out, "fold")])
    if rc != 0:
        return rc
    render_garments(os.path.join(args.out, "garments"), args.seed, args.per_category)
    print(f"demo done in {time.time() - t0:.0f} s; see {args.out}/fold/fold.gif")
    return 0


if __name__ == "__main__":
    sys.exit(main())
