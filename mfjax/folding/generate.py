"""Dataset generation: fold garments with the heuristic oracle and emit dataset records.

The work is cut into *shards*: one shard = one batch of garments of one category folded
through one stage sequence. A shard is a pure function of (config, shard index), so a
killed run that starts again recomputes exactly the missing shards (the dataset writer
skips the ones present with valid checksums) and the same seed gives the same bytes.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any, Sequence

import jax
import numpy as np

from mfjax import metrics, sim
from mfjax.garments import procedural
from mfjax.garments.garment import CATEGORIES
from mfjax.folding.plans import FoldTiming
from mfjax.folding.program import GRASP_CAPACITY, fold_sequence_host
from mfjax.folding.stages import DEFAULT_SEQUENCE, SEQUENCES, task_id

NUM_POINTS = 2048
# MetaFold's 1210 garments in its category proportions (DESIGN.md / issue 4).
PAPER_GARMENTS = {"no-sleeve": 666, "short-sleeve": 121, "long-sleeve": 146, "pants": 277}
# Garment ids are global: category c's garment i has id CATEGORY_ID_BASE * c + i.
CATEGORY_ID_BASE = 100_000


@dataclasses.dataclass(frozen=True)
class GenConfig:
    """What a dataset is made of (JSON-serialisable; saved in the dataset's config).

    garments: garments per category.
    resolution: target vertices per garment.
    batch: garments folded together in one `jit(vmap)` call (one shard).
    variants: "all" (default and mirrored/reordered sequences) or "default".
    seed: the one seed everything derives from.
    num_points: points sampled per trajectory (the same vertex ids in every frame).
    test_every: garment id divisible by this -> test split (MetaFold's rule: 5).
    collision_distance: simulator self-collision thickness (m).
    """

    garments: dict[str, int] = dataclasses.field(default_factory=lambda: dict(PAPER_GARMENTS))
    resolution: int = 2000
    batch: int = 16
    variants: str = "all"
    seed: int = 0
    num_points: int = NUM_POINTS
    test_every: int = 5
    frames: int = 20
    steps_per_frame: int = 6

    def __post_init__(self):
        for c, n in self.garments.items():
            if c not in CATEGORIES:
                raise ValueError(f"unknown category {c!r} in garments; expected {CATEGORIES}")
            if int(n) < 0:
                raise ValueError(f"garments[{c!r}] must be >= 0, got {n}")
        if self.variants not in ("all", "default"):
            raise ValueError(f"variants must be 'all' or 'default', got {self.variants!r}")
        if self.batch < 1 or self.resolution < 100 or self.num_points < 1:
            raise ValueError("batch must be >= 1, resolution >= 100, num_points >= 1")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["garments"] = {c: int(self.garments.get(c, 0)) for c in CATEGORIES}
        return d

    @property
    def timing(self) -> FoldTiming:
        return FoldTiming(frames=self.frames, steps_per_frame=self.steps_per_frame)

    def sequences(self, category: str) -> tuple[tuple[str, ...], ...]:
        return SEQUENCES[category] if self.variants == "all" else (DEFAULT_SEQUENCE[category],)


@dataclasses.dataclass(frozen=True)
class ShardSpec:
    index: int
    category: str
    sequence: tuple[str, ...]
    sequence_index: int
    garment_indices: tuple[int, ...]  # within the category


def plan_shards(config: GenConfig) -> list[ShardSpec]:
    """The deterministic list of shards of a dataset."""
    shards = []
    for category in CATEGORIES:
        n = int(config.garments.get(category, 0))
        for si, seq in enumerate(config.sequences(category)):
            for start in range(0, n, config.batch):
                idx = tuple(range(start, min(n, start + config.batch)))
                shards.append(ShardSpec(len(shards), category, seq, si, idx))
    return shards


def num_trajectories(config: GenConfig) -> int:
    return sum(len(s.sequence) * len(s.garment_indices) for s in plan_shards(config))


def _rng(config: GenConfig, *parts) -> np.random.Generator:
    salt = zlib.crc32(repr(parts).encode())
    return np.random.default_rng([config.seed, salt])


def garment_params(config: GenConfig, category: str) -> np.ndarray:
    return procedural.sample_params(config.seed, category, int(config.garments.get(category, 0)))


def build_shard_garments(config: GenConfig, spec: ShardSpec, params: np.ndarray):
    return [procedural.build_garment(spec.category, params[i], resolution=config.resolution,
                                     name=f"{spec.category}-{i:05d}")
            for i in spec.garment_indices]


def _sample_ids(rng, num_vertices: int, n: int) -> np.ndarray:
    # Without replacement when the mesh has enough vertices (the usual case).
    return np.sort(rng.choice(num_vertices, size=n, replace=num_vertices < n)).astype(np.int32)


def generate_shard(config: GenConfig, spec: ShardSpec, params: np.ndarray,
                   sim_params: sim.SimParams | None = None):
    """Folds one shard's garments and returns its records (see `mfjax.dataset.format`)."""
    from mfjax.language import sample_instruction  # heavy-ish import, only when generating

    garments = build_shard_garments(config, spec, params)
    results, final, counts, bits = fold_sequence_host(garments, spec.sequence, sim_params,
                                                      config.timing)
    cat_base = CATEGORY_ID_BASE * CATEGORIES.index(spec.category)
    records = []
    for b, g in enumerate(garments):
        gi = spec.garment_indices[b]
        v = int(counts[b])
        x0, x1 = g.vertices, final[b, :v]
        ok = bool(metrics.success(spec.category, x0, x1)) and not (int(bits[b]) & sim.NONFINITE)
        ids = _sample_ids(_rng(config, "points", spec.category, gi), v, config.num_points)
        pvec = np.zeros(16, np.float32)
        vec = np.asarray(g.params["vector"], np.float32)[:16]
        pvec[:len(vec)] = vec
        for s, side in enumerate(spec.sequence):
            r = results[s]
            tid = task_id(spec.category, side)
            text = sample_instruction(tid, _rng(config, "text", spec.category, gi, spec.sequence_index, s))
            gids = r.grasp_vertex_ids[b]
            rec = {
                "trajectory": r.frames[b][:, ids].astype(np.float32),
                "vertex_ids": ids,
                "grasp_vertex_ids": np.where(gids < v, gids, -1).astype(np.int32)[:, :GRASP_CAPACITY],
                "grasp_paths": np.where(r.plan.active[b][:, None, None], r.grasp_paths[b], 0.0).astype(np.float32),
                "grasp_active": np.asarray(r.plan.active[b], bool),
                "garment_id": np.int32(cat_base + gi),
                "stage": np.int32(s),
                "success": np.bool_(ok),
                "params": pvec,
                "category": spec.category,
                "task_id": tid,
                "text": text,
            }
            records.append(rec)
    return records
