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
from mfjax.control.closed_loop import LoopConfig, Planner, fold_closed_loop, stack_grasp_flags
from mfjax.folding import fold_sequence_host, num_grippers, split_task_id
from mfjax.folding.plans import FoldTiming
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
def _loop_fn(stage_grippers: tuple[int, ...], config: LoopConfig):
    """The batched loop `fn(planner, model, state, point_ids, emb, lower_half, keys,
    tolerances, stack, regrasp)`; `lower_half` (bool [S]), `tolerances` (float32 [S], each
    stage's replan tolerance), `stack` (bool [S], the stages that pinch the stack) and
    `regrasp` (float32 [2]: the regrasp motion and length fraction) are arguments, so stage
    plans that differ only in which stages are bottom-up, or configs only in tolerance
    values, grasp_stack True / "bottom_up", regrasp_motion or regrasp_length's value
    (`_program_config`), share one compilation."""
    def one(planner, model, state, point_ids, emb, lower_half, key, tolerances, stack, regrasp):
        return fold_closed_loop(planner, model, state, point_ids, emb, stage_grippers, key,
                                config, lower_half, stage_tolerances=tolerances,
                                stage_stack_grasp=stack, regrasp_motion=regrasp[0],
                                regrasp_length=regrasp[1])
    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, None, 0, None, None, None)))


def _program_config(config: LoopConfig) -> LoopConfig:
    """`config` as the key of its compiled loop: the tolerance's values, which stages
    pinch the stack and the regrasp motion go in as arguments, so only whether each is on
    stays in the key."""
    return config.replace(replan_tolerance=1.0 if config.tolerance_on else 0.0,
                          grasp_stack=bool(config.grasp_stack),
                          regrasp_motion=LoopConfig.regrasp_motion,
                          regrasp_length=1.0 if config.regrasp_length > 0.0 else 0.0)


@functools.lru_cache(maxsize=None)
def default_arm():
    """The xArm6 model (`mfjax.robot.load_arm`), loaded once."""
    from mfjax import robot
    return robot.load_arm()


@functools.lru_cache(maxsize=None)
def _hardware_loop_fn(stage_grippers: tuple[int, ...], config: LoopConfig):
    """`_loop_fn` with the arms (mounts, q_park batched) and/or the camera (shared):
    `fn(planner, model, state, point_ids, emb, lower_half, keys, tolerances, stack, regrasp,
    mounts, q_park, camera)`."""
    def one(planner, model, state, point_ids, emb, lower_half, key, tolerances, stack, regrasp,
            mounts, q_park, camera):
        setup = None
        if config.robot == "arm":
            from mfjax import robot
            setup = robot.ArmSetup(arm=default_arm(), mounts=mounts, q_park=q_park)
        return fold_closed_loop(planner, model, state, point_ids, emb, stage_grippers, key,
                                config, lower_half, arm_setup=setup, camera=camera,
                                stage_tolerances=tolerances, stage_stack_grasp=stack,
                                regrasp_motion=regrasp[0], regrasp_length=regrasp[1])
    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None, None, 0, None, None, None, 0, 0,
                                          None)))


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


def _start_positions(garments: Sequence, start_positions, rest: np.ndarray) -> np.ndarray:
    """float32 [B, V_cap, 3]: the rest positions `rest` [B, V_cap, 3] with each garment's
    vertex rows taken from `start_positions` ([B, n, 3], or one [n_i, 3] array per
    garment, n at least the garment's vertex count); the rows past a garment's vertices
    are padding (another batch's, say) and ignored: the padding keeps the rest positions."""
    b, cap = rest.shape[:2]
    if isinstance(start_positions, (list, tuple)):
        if len(start_positions) != b:
            raise ValueError(f"start_positions: {len(start_positions)} arrays for {b} garments")
        rows = [np.asarray(x, np.float32) for x in start_positions]
    else:
        arr = np.asarray(start_positions, np.float32)
        if arr.ndim != 3 or arr.shape[0] != b:
            raise ValueError(f"start_positions must be [{b}, n, 3] or a list of "
                             f"{b} arrays [n_i, 3], got shape {arr.shape}")
        rows = list(arr)
    out = np.array(rest, np.float32)
    for i, (g, x) in enumerate(zip(garments, rows)):
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < g.num_vertices:
            raise ValueError(f"start_positions of garment {g.name!r}: expected [n, 3] with "
                             f"n >= {g.num_vertices} (its vertices), got {x.shape}")
        if not np.all(np.isfinite(x[:g.num_vertices])):
            raise ValueError(f"start_positions of garment {g.name!r} are not all finite")
        out[i, :g.num_vertices] = x[:g.num_vertices]
    return out


def start_batch(garments: Sequence, sim_params: sim.SimParams | None = None,
                start_positions=None, round_to: int | None = None):
    """(model, state) of a padded batch of garments at rest at their rest shape, or at
    `start_positions` (as `run_closed_loop` takes them), after the collision separation
    every fold starts with (`SEPARATE_ITERATIONS` position-only projections)."""
    model, _ = sim.build_batch(list(garments), sim_params or sim.SimParams(), round_to=round_to)
    x = model.rest_positions if start_positions is None else jnp.asarray(
        _start_positions(garments, start_positions, np.asarray(model.rest_positions)))
    # Push apart pairs closer than the collision distance first, so the layers do not pop.
    return model, sim.init_batch(model, x, separate_iterations=SEPARATE_ITERATIONS)


def run_closed_loop(planner: Planner, garments: Sequence, stages: StagePlan, seed: int = 0,
                    config: LoopConfig = LoopConfig(), sim_params: sim.SimParams | None = None,
                    mounts=None, start_positions=None, round_to: int | None = None):
    """Folds a batch of garments of one category in closed loop (`mounts`: where the arms
    stand with config.robot="arm", default beside each garment; see `hardware_inputs`).
    `round_to`: capacities rounded up as in `sim.build_batch`, so batches of garments of
    similar size reuse one compiled loop (V_cap below is then the rounded capacity).

    `start_positions` (optional): where the garments start instead of their rest shape,
    float [B, n, 3] or a list of B arrays [n_i, 3] (n at least the garment's vertex
    count; rows past a garment's vertices are ignored: the batch's padding keeps the
    rest positions); the garments start at rest there (zero velocity), after the same
    collision separation as the default start (`SEPARATE_ITERATIONS` position-only
    projections).

    Returns dict with `final` float32 [B, V_cap, 3], `counts` [B], `frames`
    [B, T, V_cap, 3], `trace` (LoopTrace, batched; `.arm` / `.camera` with
    config.robot="arm" / observe="camera"), `error_bits` [B], `point_ids` int32 [B, N]
    (the observed vertex ids); with the arms also `mounts` (robot.Mount, [B, 2] bases).
    """
    model, state = start_batch(garments, sim_params, start_positions, round_to)
    n = planner.cvae_config.num_points
    ids = np.stack([observation_ids(g.num_vertices, n, seed + i) for i, g in enumerate(garments)])
    # Garment i's key depends on (seed, i) only, so a garment folds the same alone or in a batch.
    # (one vmapped fold_in, not one dispatch per garment; the same keys)
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(
        jax.random.PRNGKey(seed), jnp.arange(len(garments), dtype=jnp.uint32))
    extra = {}
    lower_half = jnp.asarray(stages.lower_half, bool)
    config.validate()  # (the compiled loop's key no longer holds the tolerance's values)
    tolerances = jnp.asarray(config.stage_tolerances(len(stages.grippers)))
    stack = stack_grasp_flags(config, lower_half)
    regrasp = jnp.asarray([config.regrasp_motion, config.regrasp_length], jnp.float32)
    if config.robot == "floating" and config.observe == "vertices":
        fn = _loop_fn(tuple(stages.grippers), _program_config(config))
        final, trace = fn(planner, model, state, jnp.asarray(ids), jnp.asarray(stages.embeddings),
                          lower_half, keys, tolerances, stack, regrasp)
    else:
        config, mounts, q_park, camera = hardware_inputs(garments, config, mounts)
        fn = _hardware_loop_fn(tuple(stages.grippers), _program_config(config))
        final, trace = fn(planner, model, state, jnp.asarray(ids), jnp.asarray(stages.embeddings),
                          lower_half, keys, tolerances, stack, regrasp, mounts, q_park, camera)
        if mounts is not None:
            extra["mounts"] = jax.tree.map(np.asarray, mounts)
    return {"final": np.asarray(final.positions), "counts": np.array([g.num_vertices for g in garments]),
            "frames": np.asarray(trace.frames), "trace": jax.tree.map(np.asarray, trace),
            "error_bits": np.asarray(final.error_bits), "point_ids": ids, **extra}


def run_oracle(garments: Sequence, task_ids: Sequence[str], sim_params: sim.SimParams | None = None,
               timing: FoldTiming = FoldTiming(), round_to: int | None = None):
    """The heuristic fold of the same stages (the upper-bound baseline).

    Returns dict with `final` float32 [B, V_cap, 3], `counts` [B], `frames`
    [B, S * F, V_cap, 3] (every stage's frames 1..F), `stage_frames` (list over the S
    stages of float32 [B, F + 1, V_cap, 3]: frame 0 is the state before the stage, the
    frames a dataset record of the stage holds at its vertex ids), `task_ids`, `timing`
    (the FoldTiming: frame f of a stage is f * timing.steps_per_frame simulator steps
    after its start) and `error_bits` [B].
    """
    sides = [split_task_id(t)[1] for t in task_ids]
    results, final, counts, bits = fold_sequence_host(list(garments), sides, sim_params, timing,
                                                      round_to=round_to)
    frames = np.concatenate([r.frames[:, 1:] for r in results], axis=1)
    return {"final": final, "counts": counts, "frames": frames, "error_bits": bits,
            "stage_frames": [r.frames for r in results], "task_ids": list(task_ids),
            "timing": timing}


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


# ------------------------------------------------- per-stage execution vs ground truth

MID_FRAME = 10  # the dataset frame compared in the middle of a stage (issue 6: frame 10)
STAGE_METRICS = ("plan_l2_frame10", "plan_l2_frame20", "plan_chamfer_final",
                 "exec_l2_frame10", "exec_l2_final", "exec_chamfer_final",
                 "still_l2_frame10", "still_l2_final")


@dataclasses.dataclass
class StageExecution:
    """One stage of a batch of garments: the closed loop's execution and first plan from
    the oracle's state before the stage, against the oracle's frames of the stage.

    task_id: the stage.
    point_ids: int32 [B, N], the observed vertex ids (the same ids index every array).
    truth: float32 [B, 3, N, 3], the ground truth at dataset frames 0, 10 and F (the last,
      20 with the dataset's timing).
    executed: float32 [B, 2, N, 3], the closed loop at the time of frame 10 and at the end
      of its stage (after its release and settle).
    plan: float32 [B, 2, N, 3], frames 10 and F of the stage's first plan.
    metrics: name (STAGE_METRICS) -> float64 [B], metres (NaN where a frame is not finite).
    plans_used: int32 [B], the loop's plans before it judged the stage done.
    error_bits: int32 [B], the simulator's error bits after the loop's stage.
    """

    task_id: str
    point_ids: np.ndarray
    truth: np.ndarray
    executed: np.ndarray
    plan: np.ndarray
    metrics: dict[str, np.ndarray]
    plans_used: np.ndarray
    error_bits: np.ndarray


@functools.lru_cache(maxsize=None)
def _chamfer_fn():
    from mfjax.training.cvae import chamfer
    return jax.jit(jax.vmap(chamfer))


def _mean_l2(a, b) -> np.ndarray:
    return np.mean(np.linalg.norm(np.asarray(a, np.float64) - b, axis=-1), axis=-1)


def _chamfer(a, b, chunk: int = 8) -> np.ndarray:
    """Symmetric Chamfer distance (`training.cvae.chamfer`) of [B, N, 3] pairs -> [B];
    NaN where either cloud is not finite."""
    fn = _chamfer_fn()
    out = np.empty(len(a), np.float64)
    for s in range(0, len(a), chunk):
        out[s:s + chunk] = np.asarray(fn(jnp.asarray(a[s:s + chunk]), jnp.asarray(b[s:s + chunk])))
    finite = np.all(np.isfinite(a), axis=(1, 2)) & np.all(np.isfinite(b), axis=(1, 2))
    return np.where(finite, out, np.nan)


def stage_errors(truth, executed, plan) -> dict[str, np.ndarray]:
    """The STAGE_METRICS of one stage of a batch (metres; NaN where a frame is not finite).

    Args:
      truth: float [B, 3, N, 3], ground truth frames 0, 10, F.
      executed: float [B, 2, N, 3], the execution at frame 10's time and at its end.
      plan: float [B, 2, N, 3], the plan's frames 10 and F.
    Returns:
      dict name -> float64 [B]: per-point L2 (mean over the N points of the Euclidean
      distance between the same point's two positions) of the plan at frames 10 and F and
      of the execution at frame 10 and its end against frame F; the symmetric Chamfer
      distance (mean of the two mean nearest-neighbour distances) of the plan's frame F
      and of the execution's end against frame F; the still baseline (nothing moves:
      frame 0 against frames 10 and F).
    """
    truth, executed, plan = (np.asarray(a, np.float32) for a in (truth, executed, plan))
    b, n = truth.shape[0], truth.shape[2]
    if truth.shape != (b, 3, n, 3) or executed.shape != (b, 2, n, 3) or plan.shape != (b, 2, n, 3):
        raise ValueError(f"stage_errors: truth must be [B, 3, N, 3] and executed, plan "
                         f"[B, 2, N, 3]; got {truth.shape}, {executed.shape}, {plan.shape}")
    return {
        "plan_l2_frame10": _mean_l2(plan[:, 0], truth[:, 1]),
        "plan_l2_frame20": _mean_l2(plan[:, 1], truth[:, 2]),
        "plan_chamfer_final": _chamfer(plan[:, 1], truth[:, 2]),
        "exec_l2_frame10": _mean_l2(executed[:, 0], truth[:, 1]),
        "exec_l2_final": _mean_l2(executed[:, 1], truth[:, 2]),
        "exec_chamfer_final": _chamfer(executed[:, 1], truth[:, 2]),
        "still_l2_frame10": _mean_l2(truth[:, 0], truth[:, 1]),
        "still_l2_final": _mean_l2(truth[:, 0], truth[:, 2]),
    }


def loop_positions_at(start, frames, loop_steps_per_frame: int, step: int):
    """Positions [B, N, 3] `step` simulator steps after a loop stage's start.

    `start` [B, N, 3] is the stage's start (its frame 0), `frames` [B, T, N, 3] its frames
    1..T (frame j is j * loop_steps_per_frame steps after the start). Between two frames
    the positions are interpolated linearly in time.
    """
    u = step / loop_steps_per_frame
    t = frames.shape[1]
    if not 0 <= u <= t:
        raise ValueError(f"step {step} is outside the loop's stage ({t} frames of "
                         f"{loop_steps_per_frame} steps)")
    a = int(np.floor(u))
    w = u - a
    at = lambda j: start if j == 0 else frames[:, j - 1]
    return at(a) if w == 0 else (1.0 - w) * at(a) + w * at(a + 1)


def execute_stages(planner: Planner, garments: Sequence, stages: StagePlan, seed: int = 0,
                   config: LoopConfig = LoopConfig(), sim_params: sim.SimParams | None = None,
                   oracle: dict | None = None, round_to: int | None = None) -> list[StageExecution]:
    """Each stage of a batch of garments of one category executed by the closed loop from
    the oracle's state before that stage, compared with the oracle's frames of the stage.

    Ground truth: the heuristic fold (`run_oracle`, or the given `oracle`, its output for
    these garments and `stages.task_ids`), stage by stage as `fold_sequence_host` runs
    it for the dataset: a record's 21 frames are a stage's frames 0..F (F = 20) at its
    observed vertex ids, frame f being f * timing.steps_per_frame (6) simulator steps
    after the stage's start (`StageResult.frames`; the grippers move for 14 frames and
    let go, the cloth settles for 6).

    Execution: stage s alone (`run_closed_loop` with a one-stage plan), started at the
    oracle's frame 0 of stage s (at rest: zero velocity, layers separated as at any start;
    the oracle's own stage starts after a 6-frame settle, so its residual speed is small),
    with `config` and seed `seed` (the same seed and observed vertex ids for every stage).

    Time correspondence: a loop frame is config.steps_per_frame simulator steps (6 by
    default, as in the dataset, at the same dt), so with the default timings the loop's
    frame j is the dataset's frame j, one to one; otherwise the loop's positions at frame
    10's time (10 * timing.steps_per_frame steps) are interpolated linearly between its
    two nearest frames (`loop_positions_at`). "exec_l2_frame10" compares that time.
    The ends do not share a time: the loop's stage lasts until its plan says done (each
    plan executes config.replan_frames frames, at most config.max_replans plans) and then
    settles config.settle_frames frames (51 frames a grasp round by default; with
    config.regrasps a stage may grasp again, and its trace keeps every round's frames,
    the rounds not run holding its end state), the oracle's lasts F frames;
    "exec_l2_final" and "exec_chamfer_final" compare the two settled end states (the
    loop's last frame against frame F).

    Plan: the stage's first plan, as the loop made it (config.record_plans; the CVAE's
    trajectory from the first observation with z at the prior mode); its frames 10 and F
    against the same ground-truth frames (the CVAE's 21 frames are the dataset's).

    Returns:
      list over the stages of StageExecution (arrays batched over the garments).
    """
    garments = list(garments)
    cat = garments[0].category
    if any(g.category != cat for g in garments):
        raise ValueError("execute_stages: all garments of one batch must share a category")
    for t in stages.task_ids:
        if split_task_id(t)[0] != cat:
            raise ValueError(f"execute_stages: stage {t!r} is not a {cat} stage")
    if config.observe != "vertices":
        raise ValueError('execute_stages needs observe="vertices" (fixed vertex ids to compare '
                         f'with the ground truth), got {config.observe!r}')
    config = config.replace(record_plans=True).validate()
    if oracle is None:
        oracle = run_oracle(garments, stages.task_ids, sim_params, round_to=round_to)
    if list(oracle["task_ids"]) != list(stages.task_ids):
        raise ValueError(f"execute_stages: the oracle folded {oracle['task_ids']}, the stages "
                         f"are {stages.task_ids}")
    if any(f.shape[0] != len(garments) for f in oracle["stage_frames"]):
        raise ValueError(f"execute_stages: the oracle's frames are not of these {len(garments)} "
                         "garments")
    timing = oracle["timing"]
    last = timing.frames
    if planner.cvae_config.num_frames != last + 1:
        raise ValueError(f"execute_stages: the CVAE plans {planner.cvae_config.num_frames} frames, "
                         f"the ground truth has {last + 1} (FoldTiming.frames + 1)")
    mid = min(MID_FRAME, last)
    mid_step = mid * timing.steps_per_frame
    if mid_step > config.frames_per_stage * config.steps_per_frame:
        raise ValueError(f"execute_stages: the loop's stage ({config.frames_per_stage} frames of "
                         f"{config.steps_per_frame} steps) ends before frame {mid} "
                         f"({mid_step} steps)")
    out = []
    for s, tid in enumerate(stages.task_ids):
        one = StagePlan([tid], stages.embeddings[s:s + 1], (stages.grippers[s],),
                        [stages.scores[s]])
        gt_all = np.asarray(oracle["stage_frames"][s])  # [B, F + 1, V_cap, 3]
        run = run_closed_loop(planner, garments, one, seed=seed, config=config,
                              sim_params=sim_params, start_positions=gt_all[:, 0],
                              round_to=round_to)
        ids = run["point_ids"]  # [B, N]
        take = lambda a: np.take_along_axis(a, ids[:, None, :, None], axis=2)
        truth = take(gt_all[:, [0, mid, last]])
        frames = take(run["frames"])  # [B, T, N, 3]
        executed = np.stack([loop_positions_at(truth[:, 0], frames, config.steps_per_frame,
                                               mid_step), frames[:, -1]], axis=1)
        plan = np.asarray(run["trace"].plans)[:, 0][:, [mid, last]]
        out.append(StageExecution(
            task_id=tid, point_ids=ids, truth=truth, executed=executed, plan=plan,
            metrics=stage_errors(truth, executed, plan),
            plans_used=np.asarray(run["trace"].plans_used)[:, 0],
            error_bits=np.asarray(run["error_bits"])))
    return out
