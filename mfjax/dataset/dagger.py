"""Records from states the closed loop visits, labelled by the oracle (DAgger-style).

The dataset generator's records all start from the oracle's own states: a stage begins
where the oracle's previous stage left the garment. The closed loop visits other states:
its leg fold of a pair of pants, say, ends a few centimetres off the oracle's, and the
CVAE then plans the bottom-up fold from a state it never saw in training. Here the loop
folds a garment's first stages, and the oracle folds the next stage from the state the
loop left (the oracle's plans work from any state: they read the current keypoints and
the current outline). The result is a record in the dataset format whose frame 0 is a
state of the loop and whose frames are the oracle's fold from it.

`relabel_stage` runs one batch; `stage_records` turns its result into records.
`python -m experiments.gen_dagger` writes a dataset of them, which `train_cvae --data`
mixes with the generator's (roots joined by commas).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

# Garment ids: DAGGER_ID_BASE + CATEGORY_STRIDE * category + SEED_STRIDE * seed + index,
# above the generator's (below CATEGORY_ID_BASE * 4) and within int32.
DAGGER_ID_BASE = 10_000_000
CATEGORY_STRIDE = 100_000_000
SEED_STRIDE = 100_000  # garments per seed at most
MAX_SEEDS = 1000


def relabel_stage(planner, garments: Sequence, stage: int, seed: int,
                  order: Sequence[str] | None = None, config=None, encoder=None,
                  round_to: int | None = 256) -> dict[str, Any]:
    """The closed loop folds stages [0, stage) of one batch, the oracle stage `stage`.

    Args:
      planner: `closed_loop.Planner` (the models whose visited states are wanted).
      garments: garments of one category.
      stage: index (>= 1) of the stage the oracle folds, in the category's sequence.
      seed: the loop's seed (observation ids and keys, as `episode.run_closed_loop`).
      order: the stage sequence (`language.stages_for`'s `order`); default the category's.
      config: `LoopConfig` of the loop (default the shipped loop's: `LoopConfig` with
        `cli.shipped_loop_fields`, as `experiments.fold` folds).
      encoder: text encoder for the loop's stage embeddings (default the sentence encoder).
      round_to: capacity rounding of the batch (`sim.build_batch`).
    Returns dict: `task_ids` (the whole sequence), `task_id` (the relabelled stage),
      `start` float32 [B, V_cap, 3] (where the loop left each garment), `frames` float32
      [B, F + 1, V_cap, 3] (the oracle's stage from there; frame 0 the start after the
      collision separation), `grasp_paths` [B, 2, F + 1, 3], `grasp_vertex_ids` [B, 2, K],
      `active` bool [B, 2], `final` [B, V_cap, 3], `error_bits` int [B].
    """
    from mfjax.control import episode
    from mfjax.control.closed_loop import LoopConfig
    from mfjax.folding import program
    from mfjax.folding import split_task_id
    from mfjax.language import default_encoder, stages_for

    garments = list(garments)
    if not garments:
        raise ValueError("relabel_stage: no garments")
    category = garments[0].category
    if any(g.category != category for g in garments):
        raise ValueError("relabel_stage: all garments of one batch must share a category")
    tasks = stages_for(category, order)
    if not 1 <= stage < len(tasks):
        raise ValueError(f"relabel_stage: stage must be in 1..{len(tasks) - 1} for the "
                         f"sequence {tasks} (stage 0 starts from the rest shape, which the "
                         f"generator already covers), got {stage}")
    if config is None:
        from mfjax.control.cli import shipped_loop_fields
        config = LoopConfig(**shipped_loop_fields())
    lead = episode.stages_from_tasks(tasks[:stage], encoder or default_encoder())
    loop = episode.run_closed_loop(planner, garments, lead, seed=seed, config=config,
                                   round_to=round_to)
    start = loop["final"]
    model, state = episode.start_batch(garments, start_positions=start, round_to=round_to)
    side = split_task_id(tasks[stage])[1]
    final, res, _ = program.fold_stage_batch(model, state, program.keypoint_arrays(garments),
                                             category, side)
    return {"task_ids": list(tasks), "task_id": tasks[stage], "start": start,
            "frames": np.asarray(res.frames), "grasp_paths": np.asarray(res.grasp_paths),
            "grasp_vertex_ids": np.asarray(res.grasp_vertex_ids),
            "active": np.asarray(res.plan.active), "final": np.asarray(final.positions),
            "error_bits": np.asarray(final.error_bits)}


def garment_ids(category: str, seed: int, n: int) -> np.ndarray:
    """int32 [n]: the relabelled records' garment ids (distinct from the generator's and
    between seeds below MAX_SEEDS; the train/test split follows from them)."""
    from mfjax.garments.garment import CATEGORIES
    if not 0 <= seed < MAX_SEEDS or n > SEED_STRIDE:
        raise ValueError(f"garment_ids: seed must be in 0..{MAX_SEEDS - 1} and at most "
                         f"{SEED_STRIDE} garments per seed, got seed {seed}, {n} garments")
    base = DAGGER_ID_BASE + CATEGORY_STRIDE * CATEGORIES.index(category) + SEED_STRIDE * seed
    return (base + np.arange(n)).astype(np.int32)


def stage_records(garments: Sequence, relabelled: dict[str, Any], seed: int, num_points: int,
                  ids: np.ndarray, keep_failed: bool = False, index_offset: int = 0):
    """Dataset records (`mfjax.dataset.format` fields) of a `relabel_stage` result.

    Each garment's points are `num_points` vertex ids drawn as the loop observes
    (`episode.observation_ids`, seeded by seed and garment index); its text is one
    phrasing of the stage drawn from the same seed. A record is left out when its frames
    are not finite, and, unless `keep_failed`, when the relabelled stage is the last of the
    sequence and the garment does not end folded (`metrics.success`), so the records hold
    only folds the oracle finished.

    Returns (records, stats) with stats counts "garments", "records", "success",
    "dropped_nonfinite", "dropped_failed".
    """
    from mfjax import metrics
    from mfjax.control import episode
    from mfjax.dataset import format as fmt
    from mfjax.garments.outline import NUM_PARAMS
    from mfjax.language import sample_instruction

    r = relabelled
    tid = r["task_id"]
    stage = r["task_ids"].index(tid)
    last = stage == len(r["task_ids"]) - 1
    rng = np.random.default_rng([seed, 7, index_offset])  # (each batch its own texts)
    records = []
    stats = {"garments": len(garments), "records": 0, "success": 0, "dropped_nonfinite": 0,
             "dropped_failed": 0}
    for b, g in enumerate(garments):
        v = g.num_vertices
        text = sample_instruction(tid, rng)
        frames = r["frames"][b, :, :v]
        if not (np.all(np.isfinite(frames)) and np.all(np.isfinite(r["grasp_paths"][b]))):
            stats["dropped_nonfinite"] += 1
            continue
        ok = bool(metrics.success(g.category, g.vertices, r["final"][b, :v]))
        stats["success"] += ok
        if last and not ok and not keep_failed:
            stats["dropped_failed"] += 1
            continue
        pts = episode.observation_ids(v, num_points, seed * 100_000 + index_offset + b)
        records.append(fmt.stage_record(
            trajectory=frames[:, pts], vertex_ids=pts, grasp_vertex_ids=r["grasp_vertex_ids"][b],
            grasp_paths=r["grasp_paths"][b], grasp_active=r["active"][b], num_vertices=v,
            garment_id=ids[b], stage=stage, success=ok,
            params=np.reshape(g.params["vector"], NUM_PARAMS), category=g.category,
            task_id=tid, text=text))
    stats["records"] = len(records)
    return records, stats
