"""One folding episode end to end: instruction -> stages -> closed loop -> metrics.

The host-side glue the `experiments.fold` and `experiments.evaluate` scripts share:
loading the shipped models, turning an instruction into stages and embeddings, preparing
garments for the simulator, running the jitted closed loop (batched over garments), and
scoring the result against the heuristic oracle.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mfjax import metrics, sim
from mfjax.control.closed_loop import LoopConfig, Planner, fold_closed_loop
from mfjax.folding import fold_sequence_host, num_grippers, split_task_id
from mfjax.folding.program import SEPARATE_ITERATIONS

CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "data" / "checkpoints"


def load_planner(cvae_path: str | Path | None = None,
                 contact_path: str | Path | None = None) -> Planner:
    """The shipped (or given) trajectory CVAE and contact model; clear errors if absent."""
    from mfjax.models.checkpoint import load_cvae
    from mfjax.models.contact_cvae import load_contact

    cvae_path = Path(cvae_path or CHECKPOINT_DIR / "cvae")
    contact_path = Path(contact_path or CHECKPOINT_DIR / "contact")
    for p in (cvae_path, contact_path):
        if not p.with_suffix(".json").is_file():
            raise ValueError(f"no model checkpoint at {p} (expected {p}.json and "
                             f"{p}.safetensors)")
    cvae_params, cvae_config = load_cvae(cvae_path)
    contact_params, contact_config = load_contact(contact_path)
    return Planner(cvae_params=cvae_params, contact_params=contact_params,
                   cvae_config=cvae_config, contact_config=contact_config)


@dataclasses.dataclass
class StagePlan:
    task_ids: list[str]
    embeddings: np.ndarray  # float32 [S, D]
    grippers: tuple[int, ...]
    scores: list[float]

    @property
    def lower_half(self) -> tuple[bool, ...]:
        """Stages whose first grasp is restricted to the garment's lower half (bottom-up)."""
        return tuple(t.endswith("/bottom-up") for t in self.task_ids)


def plan_stages(instruction: str, category: str, encoder=None, complete: bool = True) -> StagePlan:
    """Matches the instruction to its stages for `category` and embeds each stage.

    Each stage is conditioned on its canonical description (what the CVAE was trained
    with, among paraphrases). Raises `InstructionError` on nonsense or contradictions.
    """
    from mfjax.language import complete_plan, match_instruction

    m = match_instruction(instruction, category=category, encoder=encoder)
    tids = list(m.task_ids)
    if complete:
        tids = complete_plan(tids, category)
    return stages_from_tasks(tids, encoder, [float(s) for s in m.scores])


def stages_from_tasks(task_ids: Sequence[str], encoder=None, scores=None) -> StagePlan:
    """A StagePlan for known task ids (no matching): canonical descriptions, embedded."""
    from mfjax.language import canonical_description, default_encoder

    tids = list(task_ids)
    enc = encoder or default_encoder()
    emb = np.asarray(enc.encode([canonical_description(t) for t in tids]), np.float32)
    grippers = tuple(num_grippers(*split_task_id(t)) for t in tids)
    return StagePlan(tids, emb, grippers, list(scores) if scores is not None else [1.0] * len(tids))


def observation_ids(num_vertices: int, num_points: int, seed: int) -> np.ndarray:
    """int32 [num_points] vertex ids observed as the point cloud (fixed per garment)."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(num_vertices, num_points, replace=num_vertices < num_points)).astype(np.int32)


@functools.lru_cache(maxsize=None)
def _loop_fn(stage_grippers: tuple[int, ...], lower_half: tuple[bool, ...], config: LoopConfig):
    def one(planner, model, state, point_ids, emb, key):
        return fold_closed_loop(planner, model, state, point_ids, emb, stage_grippers, key,
                                config, lower_half)
    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, 0)))


@functools.lru_cache(maxsize=None)
def default_arm():
    """The xArm6 model (`mfjax.robot.load_arm`), loaded once."""
    from mfjax import robot
    return robot.load_arm()


@functools.lru_cache(maxsize=None)
def _hardware_loop_fn(stage_grippers: tuple[int, ...], lower_half: tuple[bool, ...],
                      config: LoopConfig):
    """`_loop_fn` with the arms (mounts, q_park batched) and/or the camera (shared)."""
    def one(planner, model, state, point_ids, emb, key, mounts, q_park, camera):
        setup = None
        if config.robot == "arm":
            from mfjax import robot
            setup = robot.ArmSetup(arm=default_arm(), mounts=mounts, q_park=q_park)
        return fold_closed_loop(planner, model, state, point_ids, emb, stage_grippers, key,
                                config, lower_half, arm_setup=setup, camera=camera)
    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, 0, 0, 0, None)))


def hardware_inputs(garments: Sequence, config: LoopConfig, mounts=None):
    """(config, mounts, q_park, camera) for `config.robot` / `config.observe`: the arms
    beside each garment (`robot.outline_mounts`; or the given `mounts`, robot.Mount with
    pos [B, 2, 3], yaw [B, 2]), the top-down D435 with a raster tile
    that covers every triangle of the flat garments 1.5 times (lifted cloth is nearer the
    camera; an overflow is reported in `trace.camera.overflow`)."""
    q_park = camera = None
    if config.robot == "arm":
        from mfjax import robot
        setup = robot.make_arm_setup(vertices=[g.vertices for g in garments], arm=default_arm())
        if mounts is not None:
            mounts = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), mounts)
            if mounts.pos.shape != (len(garments), 2, 3) or mounts.yaw.shape != (len(garments), 2):
                raise ValueError(f"mounts: pos must be [{len(garments)}, 2, 3] and yaw "
                                 f"[{len(garments)}, 2], got {mounts.pos.shape}, {mounts.yaw.shape}")
        mounts, q_park = (setup.mounts if mounts is None else mounts), setup.q_park
    else:
        mounts = None
    if config.observe == "camera":
        from mfjax import perception
        camera = perception.d435()
        need = max(perception.tile_for(camera, g.vertices, g.faces) for g in garments)
        config = config.replace(camera_tile=max(config.camera_tile, int(1.5 * need) + 2))
    return config, mounts, q_park, camera


def run_closed_loop(planner: Planner, garments: Sequence, stages: StagePlan, seed: int = 0,
                    config: LoopConfig = LoopConfig(), sim_params: sim.SimParams | None = None,
                    mounts=None):
    """Folds a batch of garments of one category in closed loop (`mounts`: where the arms
    stand with config.robot="arm", default beside each garment; see `hardware_inputs`).

    Returns dict with `final` float32 [B, V_cap, 3], `counts` [B], `frames`
    [B, T, V_cap, 3], `trace` (LoopTrace, batched; `.arm` / `.camera` with
    config.robot="arm" / observe="camera"), `error_bits` [B]; with the arms also `mounts`
    (robot.Mount, [B, 2] bases).
    """
    model, _ = sim.build_batch(list(garments), sim_params or sim.SimParams())
    # Push apart pairs closer than the collision distance first, so the layers do not pop.
    state = jax.jit(jax.vmap(lambda m: sim.init(m, separate_iterations=SEPARATE_ITERATIONS)))(model)
    n = planner.cvae_config.num_points
    ids = np.stack([observation_ids(g.num_vertices, n, seed + i) for i, g in enumerate(garments)])
    # Garment i's key depends on (seed, i) only, so a garment folds the same alone or in a batch.
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(seed), i) for i in range(len(garments))])
    extra = {}
    if config.robot == "floating" and config.observe == "vertices":
        fn = _loop_fn(tuple(stages.grippers), stages.lower_half, config)
        final, trace = fn(planner, model, state, jnp.asarray(ids), jnp.asarray(stages.embeddings), keys)
    else:
        config, mounts, q_park, camera = hardware_inputs(garments, config, mounts)
        fn = _hardware_loop_fn(tuple(stages.grippers), stages.lower_half, config)
        final, trace = fn(planner, model, state, jnp.asarray(ids), jnp.asarray(stages.embeddings),
                          keys, mounts, q_park, camera)
        if mounts is not None:
            extra["mounts"] = jax.tree.map(np.asarray, mounts)
    return {"final": np.asarray(final.positions), "counts": np.array([g.num_vertices for g in garments]),
            "frames": np.asarray(trace.frames), "trace": jax.tree.map(np.asarray, trace),
            "error_bits": np.asarray(final.error_bits), **extra}


def run_oracle(garments: Sequence, task_ids: Sequence[str], sim_params: sim.SimParams | None = None):
    """The heuristic fold of the same stages (the upper-bound baseline)."""
    sides = [split_task_id(t)[1] for t in task_ids]
    results, final, counts, bits = fold_sequence_host(list(garments), sides, sim_params)
    frames = np.concatenate([r.frames[:, 1:] for r in results], axis=1)
    return {"final": final, "counts": counts, "frames": frames, "error_bits": bits}


def score(category: str, garment, final_positions, oracle_positions=None) -> dict[str, Any]:
    """The fold metrics of one garment (all its vertices, top-down)."""
    x0 = np.asarray(garment.vertices)
    x1 = np.asarray(final_positions)[: garment.num_vertices]
    out = {
        "rectangularity": float(metrics.rectangularity(x1)),
        "area_ratio": float(metrics.area_ratio(x0, x1)),
        "success": bool(metrics.success(category, x0, x1)),
        "thresholds": dict(metrics.SUCCESS_THRESHOLDS[category]),
    }
    if oracle_positions is not None:
        out["iou"] = float(metrics.iou(x1, np.asarray(oracle_positions)[: garment.num_vertices]))
    return out
