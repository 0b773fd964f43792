"""Writes the small recorded example under `data/perception/` (synthetic, rendered by
us): a sampled T-shirt lying flat, seen by the top-down D435 with depth noise.

  python -c "from mfjax.perception import record_example; record_example()"

Files: depth.png (uint16 mm, 640 x 480), mask.png (8-bit, 255 = garment), camera.json
(intrinsics, cam_to_table, noise model, seed), garment.npz (the mesh, for checks).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from mfjax.perception.camera import d435
from mfjax.perception.raster import add_depth_noise, render_depth, tile_for, to_uint16_mm

RECORDING_DIR = Path(__file__).resolve().parents[2] / "data" / "perception"


def record_example(out: str | Path | None = None, seed: int = 0, category: str = "short-sleeve",
                   resolution: int = 1200) -> Path:
    from PIL import Image

    from mfjax.garments import sample_garments

    out = Path(out or RECORDING_DIR)
    out.mkdir(parents=True, exist_ok=True)
    g = sample_garments(seed, category, 1, resolution=resolution)[0]
    cam = d435()
    v = np.asarray(g.vertices, np.float32)
    f = np.asarray(g.faces, np.int32)
    depth, mask, overflow = render_depth(cam, v, f, tile=tile_for(cam, v, f))
    if bool(overflow):
        raise RuntimeError("record_example: raster tile overflow")
    depth = add_depth_noise(jax.random.PRNGKey(seed), depth)
    Image.fromarray(to_uint16_mm(depth)).save(out / "depth.png")
    Image.fromarray((np.asarray(mask) * 255).astype(np.uint8)).save(out / "mask.png")
    (out / "camera.json").write_text(json.dumps({
        "intrinsics": cam.intrinsics(), "cam_to_table": np.asarray(cam.cam_to_table).tolist(),
        "depth_units": "uint16 millimetres, 0 = no reading",
        "noise": "sigma(z) = 0.001 + 0.0019 (z - 0.4)^2 m, Gaussian per pixel",
        "garment": g.name, "category": category, "seed": seed}, indent=2))
    np.savez_compressed(out / "garment.npz", vertices=v, faces=f)
    return out
