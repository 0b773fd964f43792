"""Fold programs: run a garment's fold stages in the simulator and record trajectories.

`fold_stage` is pure (one garment): `plan_stage_inputs`, then `rollout_stage`.
`fold_stage_batch` jit-vmaps the two halves apart (the rollout is one program for every
stage). `fold_sequence_host` is the host driver the oracle baseline uses: it folds a
padded batch stage by stage and, when a collision buffer overflows, reallocates the
capacities and redoes the stage (never truncates).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mfjax import sim
from mfjax.folding.plans import FoldPlan, FoldTiming, plan_stage, stage_controls

GRASP_CAPACITY = 32  # vertex ids recorded per gripper (padded with -1)
SEPARATE_ITERATIONS = 30  # collision projections at init (see `sim.init`)


@struct.dataclass
class StageResult:
    """What one fold stage produced (one garment; add a leading batch axis for a batch).

    frames: float32 [F + 1, V, 3]: frame 0 is the state before the stage.
    grasp_paths: float32 [2, F + 1, 3]: gripper position at each frame.
    grasp_vertex_ids: int32 [2, GRASP_CAPACITY], -1 padded: vertices each gripper took.
    plan: the FoldPlan.
    """

    frames: jax.Array
    grasp_paths: jax.Array
    grasp_vertex_ids: jax.Array
    plan: FoldPlan


def grasp_set(positions, vertex_mask, point, radius, capacity: int = GRASP_CAPACITY):
    """Ids of the vertices within `radius` of `point`, nearest first, -1 padded [capacity]."""
    d2 = jnp.sum((positions - point) ** 2, axis=-1)
    d2 = jnp.where(vertex_mask, d2, jnp.inf)
    neg, idx = jax.lax.top_k(-d2, capacity)
    return jnp.where(-neg < radius**2, idx, -1).astype(jnp.int32)


@struct.dataclass
class StageInputs:
    """The oracle's plan of one stage, as the simulator and the dataset need it (one garment).

    gripper_pos: float32 [T, 2, 3] and gripper_on: bool [T, 2], the controls of the
      T = timing.num_steps simulator steps.
    grasp_vertex_ids: int32 [2, GRASP_CAPACITY], -1 padded: the vertices within the grasp
      radius of each active gripper's grasp point (nearest first).
    plan: the FoldPlan (grasp points, targets, active).
    """

    gripper_pos: jax.Array
    gripper_on: jax.Array
    grasp_vertex_ids: jax.Array
    plan: FoldPlan


def plan_stage_inputs(model: sim.ClothModel, state: sim.ClothState, keypoints, category: str,
                      side: str, timing: FoldTiming) -> StageInputs:
    """Plans one heuristic fold stage for one garment from its current state.

    The planning half of `fold_stage` (which then rolls the simulator out); the dataset
    generator calls it on its own and compiles the rollout apart
    (`mfjax.folding.generate`).

    Args:
      model, state: one garment's ClothModel and current ClothState.
      keypoints: dict name -> int32 scalar vertex id.
      category, side: static stage selector.
      timing: FoldTiming (static).
    Returns:
      StageInputs.
    """
    x0 = state.positions
    plan = plan_stage(category, side, x0, keypoints, model.vertex_mask)
    pos, on = stage_controls(plan, x0, timing, model.params.dt)
    ids = jax.vmap(lambda p: grasp_set(x0, model.vertex_mask, p, model.params.grasp_radius))(
        plan.grasp_points)
    ids = jnp.where(plan.active[:, None], ids, -1)
    return StageInputs(gripper_pos=pos, gripper_on=on, grasp_vertex_ids=ids, plan=plan)


def rollout_stage(model: sim.ClothModel, state: sim.ClothState, inputs: StageInputs,
                  timing: FoldTiming, self_collision: bool = True):
    """The rollout half of `fold_stage`: the simulator driven by a planned stage's controls
    (one garment; `timing` and `self_collision` static). Nothing in it depends on the
    category or the side, so one compiled program serves every stage.

    Returns:
      (new state, StageResult).
    """
    x0 = state.positions
    pos, plan = inputs.gripper_pos, inputs.plan
    controls = sim.Control(gripper_pos=pos, gripper_on=inputs.gripper_on)
    state, frames = sim.rollout(model, state, controls, timing.steps_per_frame, self_collision)
    frames = jnp.concatenate([x0[None], frames], axis=0)
    k = timing.steps_per_frame
    paths = jnp.concatenate([plan.grasp_points[None], pos[k - 1::k]], axis=0)  # [F+1, 2, 3]
    return state, StageResult(frames=frames, grasp_paths=jnp.swapaxes(paths, 0, 1),
                              grasp_vertex_ids=inputs.grasp_vertex_ids, plan=plan)


def fold_stage(model: sim.ClothModel, state: sim.ClothState, keypoints, category: str,
               side: str, timing: FoldTiming, self_collision: bool = True):
    """Runs one heuristic fold stage for one garment: `plan_stage_inputs` (same
    arguments), then `rollout_stage` (`self_collision` static).

    Returns:
      (new state, StageResult).
    """
    inputs = plan_stage_inputs(model, state, keypoints, category, side, timing)
    return rollout_stage(model, state, inputs, timing, self_collision)


# The batched halves are compiled apart: the planning per (category, side), small; the
# rollout once for every stage (a T-shirt's three stages compiled the fused stage three
# times, 12-14 s each on the 2-core CPU).
@functools.lru_cache(maxsize=None)
def batched_plan_stage_inputs(category: str, side: str, timing: FoldTiming):
    """`plan_stage_inputs` as jit(vmap) over a padded batch, one compilation per (category,
    side, timing): (model, state, keypoints) -> StageInputs (batched). The oracle here and
    the dataset generator share it."""
    return jax.jit(jax.vmap(functools.partial(plan_stage_inputs, category=category, side=side,
                                              timing=timing)))


@functools.lru_cache(maxsize=None)
def _batched_rollout(timing: FoldTiming, self_collision: bool):
    return jax.jit(jax.vmap(functools.partial(rollout_stage, timing=timing,
                                              self_collision=self_collision)))


def keypoint_arrays(garments) -> dict[str, jnp.ndarray]:
    """Stack the garments' keypoint ids into dict name -> int32 [B] (one category)."""
    names = sorted(garments[0].keypoints)
    for g in garments:
        if sorted(g.keypoints) != names:
            raise ValueError(f"garment {g.name!r} has keypoints {sorted(g.keypoints)}, "
                             f"expected {names} (mixed categories in one batch?)")
    return {n: jnp.asarray([g.keypoints[n] for g in garments], jnp.int32) for n in names}


def fold_stage_batch(model, state, keypoints, category: str, side: str,
                     timing: FoldTiming = FoldTiming(), self_collision: bool = True,
                     max_retries: int = 4):
    """Host driver: one stage for a padded batch, redone with larger buffers on overflow.

    Returns (state, StageResult batched, model with the capacities finally used).
    """
    inputs = batched_plan_stage_inputs(category, side, timing)(model, state, keypoints)
    for attempt in range(max_retries + 1):
        # (a reallocation changes only the collision capacities: the plan stays valid)
        new_state, result = _batched_rollout(timing, self_collision)(model, state, inputs)
        before = np.asarray(state.error_bits) & sim.OVERFLOW_BITS
        now = np.asarray(new_state.error_bits) & sim.OVERFLOW_BITS
        if not np.any(now & ~before):
            return new_state, result, model
        if attempt == max_retries:
            raise RuntimeError(
                f"fold_stage_batch: collision buffers still overflow after {max_retries} "
                f"reallocations ({sim.describe_errors(int(np.bitwise_or.reduce(now.ravel())))})")
        need_cell = int(np.max(np.asarray(new_state.max_cell_occupancy)))
        need_nbr = int(np.max(np.asarray(new_state.max_neighbours)))
        model = sim.with_capacity(
            model,
            cell_capacity=max(int(np.ceil(model.cell_capacity * 1.5)), int(np.ceil(need_cell * 1.25))),
            neighbour_capacity=max(int(np.ceil(model.neighbour_capacity * 1.5)),
                                   int(np.ceil(need_nbr * 1.25))))
    raise AssertionError("unreachable")


def shard_batch(tree):
    """Places a batch pytree (leading axis B) across every local device along B.

    With one device, or B not divisible by the device count, it is returned as is; `jit`
    then partitions the vmapped computation over the devices that hold the batch.
    """
    devices = jax.local_devices()
    leaves = jax.tree.leaves(tree)
    if len(devices) < 2 or not leaves:
        return tree
    b = leaves[0].shape[0]
    if b % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.device_put(tree, spec)


def fold_sequence_host(garments, sides, params: sim.SimParams | None = None,
                       timing: FoldTiming = FoldTiming(), self_collision: bool = True,
                       round_to: int | None = None):
    """Folds a list of garments of one category through the stages `sides` (`round_to`:
    capacities rounded up as in `sim.build_batch`, to share compiled programs).

    Returns:
      (results: list over stages of StageResult with batch axis [B, ...] as NumPy,
       final positions float32 [B, V_cap, 3], vertex counts int [B], error bits int [B]).
    """
    category = garments[0].category
    if any(g.category != category for g in garments):
        raise ValueError("fold_sequence_host: all garments of one batch must share a category")
    params = params or sim.SimParams()
    model, _ = sim.build_batch(garments, params, round_to=round_to)
    # Push apart pairs closer than the collision distance first, so the layers do not pop.
    state = sim.init_batch(model, separate_iterations=SEPARATE_ITERATIONS)
    kps = keypoint_arrays(garments)
    model, state, kps = shard_batch((model, state, kps))
    results = []
    for side in sides:
        state, res, model = fold_stage_batch(model, state, kps, category, side, timing,
                                             self_collision)
        results.append(jax.tree.map(np.asarray, res))
    counts = np.asarray([g.num_vertices for g in garments])
    return results, np.asarray(state.positions), counts, np.asarray(state.error_bits)
