"""Demo: render one garment of each category, and a 16-per-category grid, to PNG.

    python -m experiments.demo --out demo_out [--seed 0] [--per-category 16]
"""

from __future__ import annotations

import argparse
import json
import os
import time

from mfjax import render
from mfjax.garments import CATEGORIES, sample_garments


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-category", type=int, default=16, help="garments per category in the grid")
    ap.add_argument("--grid-resolution", type=int, default=1200,
                    help="target vertices of the grid garments (single renders use 3000)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "demo_config.json"), "w") as f:
        json.dump(vars(args), f, indent=2)
    t0 = time.time()
    written = []
    grid = []
    for cat in CATEGORIES:
        g = sample_garments(args.seed, cat, 1)[0]
        written.append(render.render_garment(g, os.path.join(args.out, f"{cat}.png")))
        print(f"{cat:13s} {g.name:24s} V={g.num_vertices} F={g.num_faces} -> {written[-1]}")
        grid += sample_garments(args.seed + 1, cat, args.per_category,
                                resolution=args.grid_resolution)
    path = os.path.join(args.out, "grid.png")
    written.append(render.render_grid(grid, path, ncols=args.per_category // 2 or 1, keypoints=True))
    print(f"grid of {len(grid)} garments ({args.per_category} per category, rows by category) -> {path}")
    print(f"wrote {len(written)} files in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
