"""SYNTHETIC stand-in fold trajectories, for tests and for model development before real data.

Not simulated and never used by `experiments.gen_data`. Each synthetic garment is a flat
single-layer sheet (a rectangle for no-sleeve, a T for short/long-sleeve, a rectangle with
a crotch gap for pants) sampled on a grid of "mesh vertices". Each fold stage starts from
the flat sheet and rigidly rotates the moving part about the fold line by 0..pi (a smooth
ease-in/out), so every moved point travels on a semicircular arc and lands mirrored across
the line, lifted by a layer gap. Grippers hold the vertices around the grasp keypoints
(hem corners, cuff, waist/cuff corners) and their paths are those vertices' positions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mfjax.garments.garment import CATEGORIES

# Stages of each category (task method per stage); mirrored variants swap left/right.
STAGES = {
    "no-sleeve": ("bottom-up",),
    "short-sleeve": ("left", "right", "bottom-up"),
    "long-sleeve": ("left", "right", "bottom-up"),
    "pants": ("left", "bottom-up"),
}
NOUN = {"no-sleeve": "no-sleeve cloth", "short-sleeve": "short-sleeve cloth",
        "long-sleeve": "long-sleeve cloth", "pants": "pants"}
METHOD_TEXT = {"bottom-up": "bottom-up", "left": "from the left", "right": "from the right"}
SYNTHETIC_PARAM_NAMES = ("category_index", "body_width", "body_height", "sleeve_length",
                         "sleeve_width", "crotch_gap", "fold_offset")
TABLE_Z = 0.002       # height of the flat sheet (half a cloth thickness)
LAYER_GAP = 0.003     # extra height of a folded layer above the one below
GRASP_RADIUS = 0.025


def canonical_text(category: str, method: str) -> str:
    """MetaFold's canonical description, e.g. "Fold the short-sleeve cloth from the left."."""
    return f"Fold the {NOUN[category]} {METHOD_TEXT[method]}."


def _shape(category: str, rng: np.random.Generator) -> dict[str, float]:
    if category == "pants":
        return {"w": rng.uniform(0.40, 0.55), "h": rng.uniform(0.80, 1.00), "L": 0.0, "s": 0.0,
                "gap": rng.uniform(0.04, 0.08), "rise": rng.uniform(0.25, 0.32)}
    p = {"w": rng.uniform(0.40, 0.60), "h": rng.uniform(0.55, 0.75), "L": 0.0, "s": 0.0,
         "gap": 0.0, "rise": 0.0}
    if category == "short-sleeve":
        p.update(L=rng.uniform(0.12, 0.20), s=rng.uniform(0.15, 0.20))
    elif category == "long-sleeve":
        p.update(L=rng.uniform(0.45, 0.60), s=rng.uniform(0.12, 0.16))
    return p


def _inside(category: str, p: dict[str, float], xy: np.ndarray) -> np.ndarray:
    x, y = xy[:, 0], xy[:, 1]
    w, h = p["w"], p["h"]
    body = (np.abs(x) <= w / 2) & (np.abs(y) <= h / 2)
    if category == "pants":
        crotch = (np.abs(x) < p["gap"] / 2) & (y < h / 2 - p["rise"])
        return body & ~crotch
    if p["L"] > 0:
        sleeve = (np.abs(x) <= w / 2 + p["L"]) & (y <= h / 2) & (y >= h / 2 - p["s"])
        return body | sleeve
    return body


def _mesh(category: str, p: dict[str, float], min_vertices: int) -> np.ndarray:
    """Grid vertices [V, 2] inside the shape, at least `min_vertices` of them."""
    area = p["w"] * p["h"] + 2 * p["L"] * p["s"]
    spacing = np.sqrt(area / (1.3 * min_vertices))
    half_x = p["w"] / 2 + p["L"]
    while True:
        xs = np.arange(-half_x, half_x + 1e-9, spacing)
        ys = np.arange(-p["h"] / 2, p["h"] / 2 + 1e-9, spacing)
        gx, gy = np.meshgrid(xs - (xs[-1] + xs[0]) / 2, ys - (ys[-1] + ys[0]) / 2)
        xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
        xy = xy[_inside(category, p, xy)]
        if xy.shape[0] >= min_vertices:
            return xy
        spacing *= 0.9


def _fold_line(category: str, method: str, p: dict[str, float], offset: float):
    """(point on the line a [2], unit normal n [2] pointing into the moving part)."""
    if method == "bottom-up":
        if category == "pants":
            return np.array([0.0, 0.0]), np.array([0.0, -1.0])
        return np.array([0.0, -p["h"] / 2 + p["h"] * (0.5 + offset)]), np.array([0.0, -1.0])
    sign = -1.0 if method == "left" else 1.0
    if category == "pants":
        return np.array([0.0, 0.0]), np.array([sign, 0.0])
    return np.array([sign * (p["w"] / 2 - p["w"] * (0.15 + offset)), 0.0]), np.array([sign, 0.0])


def _grasp_points(category: str, method: str, p: dict[str, float]) -> list[np.ndarray | None]:
    w, h = p["w"], p["h"]
    if method == "bottom-up":
        return [np.array([-w / 2, -h / 2]), np.array([w / 2, -h / 2])]
    sign = -1.0 if method == "left" else 1.0
    if category == "pants":  # waist corner and cuff outer corner of the moving leg
        return [np.array([sign * w / 2, h / 2]), np.array([sign * w / 2, -h / 2])]
    cuff = np.array([sign * (w / 2 + p["L"]), h / 2 - p["s"] / 2]) if p["L"] > 0 else \
        np.array([sign * w / 2, h / 2])
    grips: list[np.ndarray | None] = [cuff, None]
    return grips if method == "left" else grips[::-1]


def _rotate(xy0: np.ndarray, a: np.ndarray, n: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Positions [F, V, 3] of sheet points `xy0` [V, 2] folded by angles `theta` [F]."""
    d = (xy0 - a) @ n                                  # distance into the moving side
    moving = d > 0
    base = xy0 - np.outer(d, n)                        # foot on the line
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    dm = np.where(moving, d, 0.0)[None]
    xy = base[None] + (dm * c)[..., None] * n + np.where(moving, 0.0, d)[None, :, None] * n
    z = TABLE_Z + np.where(moving[None], dm * s + LAYER_GAP * (1 - c), 0.0)
    return np.concatenate([xy, z[..., None]], axis=-1)


def synthetic_records(n: int, seed: int, num_points: int = 2048, num_frames: int = 21,
                      max_grasp: int = 8, num_params: int = 8,
                      mirror_probability: float = 0.5) -> list[dict[str, Any]]:
    """`n` SYNTHETIC fold-stage records (the dataset record layout of `mfjax.dataset.format`).

    Garments cycle through the categories (garment g has category CATEGORIES[g % 4]) and
    contribute one record per stage of `STAGES` (left/right swapped with
    `mirror_probability`), until `n` records exist. Deterministic in `seed`.

    Returns a list of dicts with `trajectory` float32 [num_frames, num_points, 3],
    `vertex_ids` int32 [num_points], `grasp_vertex_ids` int32 [2, max_grasp] (-1 padded),
    `grasp_paths` float32 [2, num_frames, 3], `grasp_active` bool [2], `garment_id`,
    `stage`, `success` (True), `params` float32 [num_params], `category`, `task_id`, `text`.
    """
    if int(n) < 0 or int(num_points) < 1 or int(num_frames) < 2 or int(max_grasp) < 1:
        raise ValueError("need n >= 0, num_points >= 1, num_frames >= 2, max_grasp >= 1")
    if int(num_params) < len(SYNTHETIC_PARAM_NAMES):
        raise ValueError(f"num_params must be >= {len(SYNTHETIC_PARAM_NAMES)}")
    rng = np.random.default_rng(int(seed))
    t = np.linspace(0.0, 1.0, int(num_frames))
    theta = np.pi * (3 * t ** 2 - 2 * t ** 3)  # smoothstep: zero speed at both ends
    records: list[dict[str, Any]] = []
    g = 0
    while len(records) < n:
        category = CATEGORIES[g % len(CATEGORIES)]
        p = _shape(category, rng)
        offset = float(rng.uniform(-0.03, 0.03))
        xy = _mesh(category, p, int(num_points))
        stages = list(STAGES[category])
        if rng.uniform() < mirror_probability:
            stages = [{"left": "right", "right": "left"}.get(s, s) for s in stages]
        params = np.zeros(int(num_params), np.float32)
        params[:len(SYNTHETIC_PARAM_NAMES)] = [CATEGORIES.index(category), p["w"], p["h"], p["L"],
                                               p["s"], p["gap"], offset]
        for stage, method in enumerate(stages):
            if len(records) >= n:
                break
            a, nrm = _fold_line(category, method, p, offset)
            frames = _rotate(xy, a, nrm, theta).astype(np.float32)       # [F, V, 3]
            ids = np.sort(rng.choice(xy.shape[0], int(num_points), replace=False)).astype(np.int32)
            gids = np.full((2, int(max_grasp)), -1, np.int32)
            paths = np.zeros((2, int(num_frames), 3), np.float32)
            active = np.zeros(2, bool)
            for j, gp in enumerate(_grasp_points(category, method, p)):
                if gp is None:
                    continue
                dist = np.linalg.norm(xy - gp, axis=1)
                near = np.argsort(dist, kind="stable")
                held = near[dist[near] <= GRASP_RADIUS][:int(max_grasp)]
                if held.size == 0:
                    held = near[:1]
                gids[j, :held.size] = np.sort(held)
                paths[j] = frames[:, near[0]]  # the gripper rides on the nearest vertex
                active[j] = True
            records.append({
                "trajectory": frames[:, ids],
                "vertex_ids": ids,
                "grasp_vertex_ids": gids,
                "grasp_paths": paths,
                "grasp_active": active,
                "garment_id": np.int32(g),
                "stage": np.int32(stage),
                "success": np.bool_(True),
                "params": params.copy(),
                "category": category,
                "task_id": f"{category}/{method}",
                "text": canonical_text(category, method),
            })
        g += 1
    return records
