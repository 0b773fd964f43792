"""Dataset generation: fold garments with the heuristic oracle and emit dataset records.

The work is cut into *shards*: one shard = `config.batch` garments of one category, each
folded through every stage sequence of `config.sequences(category)` (the garment meshes
and simulator models are built once per shard and reused by all its sequences). A shard
is a pure function of (config, shard index): a killed run that starts again recomputes
exactly the missing shards (the dataset writer skips the complete ones) and the same seed
gives the same bytes, whatever the number of devices or processes.

Byte-identity across device counts is by construction, not by luck: XLA compiles a
vmapped batch of B garments into code whose floating-point results depend (at the last
ulp, and a cloth fold amplifies that) on B. So a shard is always simulated as exactly
`config.batch` garments on one device: a shard with fewer garments is padded with copies
of its last garment (dropped afterwards), and D local devices fold D shards at a time,
stacked along the batch axis and sharded over the devices with `jax.sharding` (one shard
per device; a last wave of fewer than D shards is padded with copies of a shard). The
per-device program is then the same as the one-device program, and so are the bytes.

Pipeline of one shard (host, device, host):
  `prepare_shard`  garments and padded simulator models (NumPy; runs in worker processes),
  `ShardFolder.fold`  the stages on the devices (overflowing collision buffers are grown
                   per shard and the stage redone, like `program.fold_stage_batch`),
  `shard_records`  sampled points, texts, success (NumPy; worker processes).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Any, Sequence

import jax
import numpy as np

from mfjax import metrics, sim
from mfjax.folding.plans import FoldTiming
from mfjax.folding.program import GRASP_CAPACITY, SEPARATE_ITERATIONS, batched_plan_stage_inputs
from mfjax.folding.stages import DEFAULT_SEQUENCE, SEQUENCES, task_id
from mfjax.garments import procedural
from mfjax.garments.garment import CATEGORIES
from mfjax.garments.outline import NUM_PARAMS, subtype_probabilities
from mfjax.sim.model import COLLISION_QUANTUM, grown_collision_capacities, round_up

NUM_POINTS = 2048
# MetaFold's 1210 garments in its category proportions (DESIGN.md / issue 4).
PAPER_GARMENTS = {"no-sleeve": 666, "short-sleeve": 121, "long-sleeve": 146, "pants": 277}
# Garment ids are global: category c's garment i has id CATEGORY_ID_BASE * c + i.
CATEGORY_ID_BASE = 100_000
# Bumped whenever the fold plans or their timing change what the oracle does; part of the
# config (and so of its hash): a dataset started by an older oracle is not resumed by a
# newer one. 2: lift ratio 0.55 -> 0.3. 3: collision capacities rounded up to multiples of
# COLLISION_QUANTUM (the same contacts; a float's rounding may differ with the shapes).
# 4: shards start from the per-category FOLDED_COLLISION_CAPACITIES (again only shapes).
ORACLE_VERSION = 4

# Simulator capacities every shard is padded to (measured maxima of procedural garments:
# V <= 1.01 x resolution, edges <= 2.97 V, faces <= 1.97 V, vertex degree <= 12, two-ring
# <= 36). The same for all categories, so one compiled rollout serves every category. A
# garment that needs more raises the whole shard's capacities (a recompile, still
# deterministic: it depends on the shard's garments only).
VERTEX_SLACK = 1.08
CAPACITY_QUANTUM = 64
VALENCE = 12
EXCLUDE_VALENCE = 40
CELL_CAPACITY = 16
NEIGHBOUR_CAPACITY = 24
MAX_CAPACITY_RETRIES = 4
# (cell, neighbour) self-collision capacities the folds grow to at resolution 2000: the
# final capacities in gen_data's report for seed 802 (session 39, H100; 32 garments a
# shard). From the rest meshes' (24, 24) or (16, 24), every pants shard grew to 40-48 in
# one retry, short-sleeve to (40, 64) in two, long-sleeve to (24, 40) in one; no-sleeve
# kept (24, 24). Each retry refolds the shard with a new compilation, so a shard starts
# here, scaled with the vertex density (resolution / FOLDED_CAPACITY_RESOLUTION); the
# layers stacked by the folds, not the rest mesh, set what a shard needs.
FOLDED_COLLISION_CAPACITIES = {"no-sleeve": (24, 24), "short-sleeve": (40, 64),
                               "long-sleeve": (24, 40), "pants": (48, 48)}
FOLDED_CAPACITY_RESOLUTION = 2000


@dataclasses.dataclass(frozen=True)
class GenConfig:
    """What a dataset is made of (JSON-serialisable; saved in the dataset's config).

    garments: garments per category.
    resolution: target vertices per garment.
    batch: garments per shard, simulated together on one device (`jit(vmap)`).
    variants: "all" (default and mirrored/reordered sequences) or "default".
    seed: the one seed everything derives from.
    num_points: points sampled per trajectory (the same vertex ids in every frame).
    test_every: garment id divisible by this -> test split (MetaFold's rule: 5).
    frames, steps_per_frame: FoldTiming of every stage (frames + 1 recorded per stage).
    full_res: also record every mesh vertex per frame (`full_trajectory` [F + 1, V, 3],
      padded with zeros to V = `full_res_capacity(config)`, and `num_vertices`).
    subtype_weights: category -> {subtype: weight}, replacing that category's subtype mix
      (e.g. {"pants": {"shorts": 4, "trousers": 1}} for a set weighted to shorts); other
      categories keep theirs. Saved (and hashed) only when given.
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
    full_res: bool = False
    subtype_weights: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for c, w in self.subtype_weights.items():
            if c not in CATEGORIES:
                raise ValueError(f"unknown category {c!r} in subtype_weights; expected {CATEGORIES}")
            subtype_probabilities(c, w)  # raises on unknown subtypes or bad weights
        for c, n in self.garments.items():
            if c not in CATEGORIES:
                raise ValueError(f"unknown category {c!r} in garments; expected {CATEGORIES}")
            if int(n) < 0:
                raise ValueError(f"garments[{c!r}] must be >= 0, got {n}")
            if int(n) >= CATEGORY_ID_BASE:
                raise ValueError(f"garments[{c!r}] must be < {CATEGORY_ID_BASE}, got {n}")
        if self.variants not in ("all", "default"):
            raise ValueError(f"variants must be 'all' or 'default', got {self.variants!r}")
        if int(self.batch) < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if int(self.resolution) < 100:
            raise ValueError(f"resolution must be >= 100 vertices, got {self.resolution}")
        if int(self.num_points) < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")
        if int(self.test_every) < 1:
            raise ValueError(f"test_every must be >= 1, got {self.test_every}")
        if int(self.frames) < 2 or int(self.steps_per_frame) < 1:
            raise ValueError(f"frames must be >= 2 and steps_per_frame >= 1, got "
                             f"{self.frames}, {self.steps_per_frame}")
        FoldTiming(frames=int(self.frames), steps_per_frame=int(self.steps_per_frame),
                   move_frames=self._move_frames())

    def _move_frames(self) -> int:
        # FoldTiming's default split (14 of 20 frames moving, the rest settling), scaled.
        return max(1, min(int(self.frames) - 1, round(0.7 * int(self.frames))))

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["garments"] = {c: int(self.garments.get(c, 0)) for c in CATEGORIES}
        if not self.full_res:  # absent unless on
            del d["full_res"]
        if self.subtype_weights:  # absent unless given, so older sets keep their hash
            d["subtype_weights"] = {c: {st: float(x) for st, x in sorted(w.items())}
                                    for c, w in sorted(self.subtype_weights.items())}
        else:
            del d["subtype_weights"]
        d["oracle_version"] = ORACLE_VERSION
        return d

    @property
    def timing(self) -> FoldTiming:
        return FoldTiming(frames=int(self.frames), steps_per_frame=int(self.steps_per_frame),
                          move_frames=self._move_frames())

    def sequences(self, category: str) -> tuple[tuple[str, ...], ...]:
        return SEQUENCES[category] if self.variants == "all" else (DEFAULT_SEQUENCE[category],)


@dataclasses.dataclass(frozen=True)
class ShardSpec:
    """One shard: garments `garment_indices` (within `category`) through every sequence."""

    index: int
    category: str
    garment_indices: tuple[int, ...]
    sequences: tuple[tuple[str, ...], ...]

    @property
    def num_records(self) -> int:
        return len(self.garment_indices) * sum(len(s) for s in self.sequences)


def plan_shards(config: GenConfig) -> list[ShardSpec]:
    """The deterministic list of shards of a dataset (category order of `CATEGORIES`)."""
    shards = []
    for category in CATEGORIES:
        n = int(config.garments.get(category, 0))
        for start in range(0, n, int(config.batch)):
            idx = tuple(range(start, min(n, start + int(config.batch))))
            shards.append(ShardSpec(len(shards), category, idx, config.sequences(category)))
    return shards


def num_trajectories(config: GenConfig) -> int:
    return sum(s.num_records for s in plan_shards(config))


def garment_id(category: str, index: int) -> int:
    return CATEGORY_ID_BASE * CATEGORIES.index(category) + int(index)


def _rng(config: GenConfig, *parts) -> np.random.Generator:
    salt = zlib.crc32(repr(parts).encode())
    return np.random.default_rng([int(config.seed), salt])


def garment_params(config: GenConfig, category: str) -> np.ndarray:
    """float32 [garments[category], NUM_PARAMS]: every garment's parameter vector."""
    return procedural.sample_params(int(config.seed), category, int(config.garments.get(category, 0)),
                                    config.subtype_weights.get(category))


def build_shard_garments(config: GenConfig, spec: ShardSpec, params: np.ndarray | None = None):
    """The shard's garments (procedural meshes at `config.resolution`)."""
    if params is None:
        params = garment_params(config, spec.category)
    return [procedural.build_garment(spec.category, params[i], resolution=int(config.resolution),
                                     name=f"{spec.category}-{i:05d}")
            for i in spec.garment_indices]


def _sample_ids(rng, num_vertices: int, n: int) -> np.ndarray:
    # Without replacement when the mesh has enough vertices (the usual case).
    return np.sort(rng.choice(num_vertices, size=n, replace=num_vertices < n)).astype(np.int32)


def point_ids(config: GenConfig, category: str, index: int, num_vertices: int) -> np.ndarray:
    """int32 [num_points]: the mesh vertices sampled for every trajectory of a garment."""
    return _sample_ids(_rng(config, "points", category, int(index)), num_vertices,
                       int(config.num_points))


def base_capacities(config: GenConfig) -> dict[str, int]:
    """The capacities every shard of `config` is padded to (see the module constants)."""
    q = CAPACITY_QUANTUM
    v = q * math.ceil(VERTEX_SLACK * int(config.resolution) / q)
    return dict(vertex_capacity=v, edge_capacity=q * math.ceil(3.0 * v / q),
                face_capacity=q * math.ceil(2.0 * v / q), edge_valence=VALENCE,
                bend_valence=VALENCE, triangle_valence=VALENCE,
                exclude_valence=EXCLUDE_VALENCE)


def full_res_capacity(config: GenConfig) -> int:
    """V, the vertex capacity the full-resolution trajectories are padded to (the same in
    every shard: the base vertex capacity of the simulator models)."""
    return base_capacities(config)["vertex_capacity"]


def _natural_capacities(model: sim.ClothModel) -> dict[str, int]:
    return dict(vertex_capacity=model.rest_positions.shape[0], edge_capacity=model.edges.shape[0],
                face_capacity=model.faces.shape[0], edge_valence=model.edge_nbr.shape[1],
                bend_valence=model.bend_nbr.shape[1], triangle_valence=model.tri_nbr.shape[1],
                exclude_valence=model.exclude_nbr.shape[1])


def _collision_capacities(model: sim.ClothModel) -> tuple[int, int]:
    return (int(model.cell_capacity), int(model.neighbour_capacity))


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def collision_floors(category: str, resolution: int) -> tuple[int, int]:
    """(cell, neighbour) capacities a shard of `category` starts from at `resolution`:
    FOLDED_COLLISION_CAPACITIES scaled by resolution / FOLDED_CAPACITY_RESOLUTION, at
    least CELL_CAPACITY / NEIGHBOUR_CAPACITY."""
    scale = int(resolution) / FOLDED_CAPACITY_RESOLUTION
    cell, nbr = FOLDED_COLLISION_CAPACITIES[category]
    return (max(CELL_CAPACITY, math.ceil(cell * scale)),
            max(NEIGHBOUR_CAPACITY, math.ceil(nbr * scale)))


def build_shard_models(config: GenConfig, garments, sim_params: sim.SimParams, category: str):
    """Padded, stacked simulator models of `garments` (NumPy leaves, batch = len(garments)).

    Capacities: `base_capacities(config)`, raised to what a garment needs if it needs more;
    collision capacities: at least `collision_floors(category, config.resolution)` and the
    occupancy measured on each rest mesh x 1.25, the max over the shard, rounded up to a
    multiple of COLLISION_QUANTUM.
    """
    caps = base_capacities(config)
    min_cell, min_nbr = collision_floors(category, int(config.resolution))
    for _ in range(2):
        try:
            singles = [sim.build_model(g.vertices, g.faces, sim_params, **caps,
                                       min_cell_capacity=min_cell,
                                       min_neighbour_capacity=min_nbr, as_numpy=True)
                       for g in garments]
            break
        except ValueError:
            # A garment exceeds a base capacity: raise the shard's to what its garments need
            # (any other problem with a mesh raises again from the unpadded build).
            for g in garments:
                nat = _natural_capacities(sim.build_model(g.vertices, g.faces, sim_params,
                                                          as_numpy=True))
                caps = {k: max(caps[k], nat[k]) for k in caps}
    else:  # pragma: no cover - the second pass uses capacities >= every garment's needs
        raise AssertionError("unreachable")
    # Rounded (as a retry's growth is), so shards of one category share a compiled rollout:
    # unrounded, the pants shards of one set needed cell capacities 20, 22 and 23, and each
    # distinct value cost a compilation, minutes on a GPU.
    cell = round_up(max(m.cell_capacity for m in singles), COLLISION_QUANTUM)
    nbr = round_up(max(m.neighbour_capacity for m in singles), COLLISION_QUANTUM)
    singles = [_to_numpy(sim.with_capacity(m, cell_capacity=cell, neighbour_capacity=nbr))
               for m in singles]
    return jax.tree.map(lambda *xs: np.stack(xs), *singles)


def _pad_rows(tree, n: int):
    """Pad every leaf's leading axis to `n` with copies of its last row."""
    def pad(a):
        a = np.asarray(a)
        if a.shape[0] >= n:
            return a
        return np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)], axis=0)
    return jax.tree.map(pad, tree)


@dataclasses.dataclass
class PreparedShard:
    """Host-side inputs of one shard (NumPy; picklable for worker processes).

    garments: the real garments (len = len(spec.garment_indices) = b).
    model: sim.ClothModel with NumPy leaves of batch config.batch (rows >= b are copies).
    keypoints: dict name -> int32 [config.batch].
    point_ids: int32 [b, num_points].
    """

    spec: ShardSpec
    garments: list
    model: Any
    keypoints: dict[str, np.ndarray]
    point_ids: np.ndarray


def prepare_shard(config: GenConfig, spec: ShardSpec, params: np.ndarray | None = None,
                  sim_params: sim.SimParams | None = None) -> PreparedShard:
    """Garments and padded simulator models of one shard (host only, deterministic)."""
    sim_params = sim_params or sim.SimParams()
    garments = build_shard_garments(config, spec, params)
    model = _pad_rows(build_shard_models(config, garments, sim_params, spec.category),
                      int(config.batch))
    names = sorted(garments[0].keypoints)
    kps = {n: np.asarray([g.keypoints[n] for g in garments], np.int32) for n in names}
    kps = _pad_rows(kps, int(config.batch))
    ids = np.stack([point_ids(config, spec.category, i, g.num_vertices)
                    for i, g in zip(spec.garment_indices, garments)])
    return PreparedShard(spec, garments, model, kps, ids)


# ----------------------------------------------------------------------------- device

@functools.lru_cache(maxsize=None)
def _rollout_fn(steps_per_frame: int, self_collision: bool):
    def f(model, state, pos, on):
        return sim.rollout(model, state, sim.Control(gripper_pos=pos, gripper_on=on),
                           steps_per_frame, self_collision)
    return jax.jit(jax.vmap(f))


@dataclasses.dataclass
class ShardOutput:
    """What folding one shard produced (NumPy, real garments only: b = len(garments)).

    stages[q][s]: dict for stage s of sequence q with
      trajectory float32 [b, F + 1, N, 3] (at the shard's point ids),
      grasp_paths float32 [b, 2, F + 1, 3], grasp_vertex_ids int32 [b, 2, K], active bool [b, 2].
    final[q]: float32 [b, V_cap, 3] positions after sequence q.
    error_bits[q]: int32 [b] simulator error bits after sequence q.
    capacity_retries: how many times a stage was redone with larger collision buffers.
    collision_capacities: {"initial": (cell, neighbour), "final": (cell, neighbour)}, the
      self-collision capacities the shard started with and ended with (after any retries).
    """

    stages: list
    final: list
    error_bits: list
    capacity_retries: int = 0
    collision_capacities: dict = dataclasses.field(default_factory=dict)


class ShardFolder:
    """Folds shards on every local device: D shards at a time, one per device.

    Args:
      config: the GenConfig.
      sim_params: simulator parameters (default SimParams()).
      devices: the devices to use (default: `jax.local_devices()`).
      self_collision: simulate cloth self-collision (static).
    """

    def __init__(self, config: GenConfig, sim_params: sim.SimParams | None = None,
                 devices: Sequence[Any] | None = None, self_collision: bool = True):
        self.config = config
        self.sim_params = sim_params or sim.SimParams()
        self.devices = list(devices if devices is not None else jax.local_devices())
        if not self.devices:
            raise ValueError("ShardFolder: no devices")
        self.mesh = jax.sharding.Mesh(np.asarray(self.devices), ("shard",))
        self.sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec("shard"))
        self.self_collision = bool(self_collision)
        self.timing = config.timing

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def _put(self, trees):
        """Stack D per-shard trees (NumPy, leading batch B) into [D * B] sharded over devices."""
        stacked = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *trees)
        return jax.device_put(stacked, self.sharding)

    def _single(self, tree):
        """A per-shard tree on the first device (unsharded batch B: the one-device program)."""
        return jax.device_put(tree, self.devices[0])

    def fold(self, prepared: Sequence[PreparedShard]) -> list[ShardOutput]:
        """Folds up to any number of prepared shards (in waves of `num_devices`)."""
        outs = []
        for w in range(0, len(prepared), self.num_devices):
            outs += self._fold_wave(list(prepared[w:w + self.num_devices]))
        return outs

    def _fold_wave(self, wave: list[PreparedShard]) -> list[ShardOutput]:
        models = [p.model for p in wave]
        outs = [ShardOutput(stages=[[] for _ in p.spec.sequences], final=[], error_bits=[],
                            collision_capacities={"initial": _collision_capacities(m)})
                for p, m in zip(wave, models)]
        # Each shard walks its own list of (sequence, stage) steps; step t of every shard is
        # run together (stacked, one shard per device) when their models are compatible.
        steps = [[(q, s, side) for q, seq in enumerate(p.spec.sequences)
                  for s, side in enumerate(seq)] for p in wave]
        states: list[Any] = [None] * len(wave)
        for t in range(max(len(s) for s in steps)):
            active = [i for i in range(len(wave)) if t < len(steps[i])]
            inputs = {}
            for i in active:
                q, s, side = steps[i][t]
                if s == 0:  # a new sequence starts from the garment at rest
                    # Layers meshed closer than the collision distance are pushed apart first (as
                    # `program.fold_sequence_host` does), so the first steps do not pop.
                    states[i] = _to_numpy(sim.init_batch(self._single(models[i]),
                                                         separate_iterations=SEPARATE_ITERATIONS))
                fn = batched_plan_stage_inputs(wave[i].spec.category, side, self.timing)
                inputs[i] = _to_numpy(fn(self._single(models[i]), self._single(states[i]),
                                         self._single(wave[i].keypoints)))
            pending = list(active)
            for _ in range(MAX_CAPACITY_RETRIES + 1):
                if not pending:
                    break
                results = self._run_rollouts(pending, models, states, inputs)
                retry = []
                for i, (new_state, frames) in results.items():
                    before = np.asarray(states[i].error_bits) & sim.OVERFLOW_BITS
                    now = np.asarray(new_state.error_bits) & sim.OVERFLOW_BITS
                    if np.any(now & ~before):
                        models[i] = grown_collision_capacities(models[i], new_state,
                                                               quantum=COLLISION_QUANTUM)
                        outs[i].capacity_retries += 1
                        retry.append(i)
                        continue
                    self._record(wave[i], outs[i], steps[i][t], states[i], inputs[i],
                                 frames, new_state)
                    states[i] = new_state
                pending = retry
            if pending:
                raise RuntimeError(
                    f"collision buffers of shards {[wave[i].spec.index for i in pending]} still "
                    f"overflow after {MAX_CAPACITY_RETRIES} reallocations")
        for out, m in zip(outs, models):
            out.collision_capacities["final"] = _collision_capacities(m)
        return outs

    def _run_rollouts(self, pending, models, states, inputs):
        """Rollouts of the pending shards, grouped by model structure, D per call."""
        groups: dict[Any, list[int]] = {}
        for i in pending:
            leaves, treedef = jax.tree.flatten(models[i])
            key = (treedef, tuple(a.shape for a in leaves))
            groups.setdefault(key, []).append(i)
        fn = _rollout_fn(self.timing.steps_per_frame, self.self_collision)
        B = int(self.config.batch)
        launched = []
        for members in groups.values():
            for c in range(0, len(members), self.num_devices):
                chunk = members[c:c + self.num_devices]
                padded = chunk + [chunk[0]] * (self.num_devices - len(chunk))
                args = self._put([(models[i], states[i], inputs[i].gripper_pos, inputs[i].gripper_on)
                                  for i in padded])
                launched.append((chunk, fn(*args)))  # asynchronous: all groups in flight
        results = {}
        for chunk, (new_state, frames) in launched:
            new_state, frames = _to_numpy(new_state), np.asarray(frames)
            for j, i in enumerate(chunk):
                rows = slice(j * B, (j + 1) * B)
                results[i] = (jax.tree.map(lambda a: a[rows], new_state), frames[rows])
        return results

    def _record(self, prep: PreparedShard, out: ShardOutput, step, state0, inputs, frames,
                new_state):
        q, s, _ = step
        b = len(prep.garments)
        pos, gids = inputs.gripper_pos, inputs.grasp_vertex_ids
        grasp_points, active = inputs.plan.grasp_points, inputs.plan.active
        k = self.timing.steps_per_frame
        x0 = np.asarray(state0.positions)[:b]
        allf = np.concatenate([x0[:, None], frames[:b]], axis=1)  # [b, F + 1, V, 3]
        traj = np.take_along_axis(allf, prep.point_ids[:, None, :, None], axis=2)
        paths = np.concatenate([grasp_points[:b, None], pos[:b, k - 1::k]], axis=1)  # [b, F+1, 2, 3]
        rec = dict(
            trajectory=traj.astype(np.float32),
            grasp_paths=np.swapaxes(paths, 1, 2).astype(np.float32),
            grasp_vertex_ids=np.asarray(gids[:b], np.int32),
            active=np.asarray(active[:b], bool))
        if self.config.full_res:
            cap = full_res_capacity(self.config)
            full = np.zeros(allf.shape[:2] + (cap, 3), np.float32)
            for i, g in enumerate(prep.garments):
                if g.num_vertices > cap:
                    raise ValueError(
                        f"shard {prep.spec.index}: garment {g.name!r} has {g.num_vertices} "
                        f"vertices, more than the full-resolution capacity {cap} (raise "
                        "VERTEX_SLACK or lower the resolution)")
                full[i, :, :g.num_vertices] = allf[i, :, :g.num_vertices]
            rec["full_trajectory"] = full
        out.stages[q].append(rec)
        if s == len(prep.spec.sequences[q]) - 1:
            out.final.append(np.asarray(new_state.positions[:b], np.float32))
            out.error_bits.append(np.asarray(new_state.error_bits[:b], np.int32))


# ----------------------------------------------------------------------------- host

def shard_records(config: GenConfig, prep: PreparedShard, out: ShardOutput):
    """The dataset records of one folded shard, and its statistics.

    A garment-sequence whose simulation produced non-finite values is left out (its
    trajectories are unusable; the statistics count it); `success` is the oracle's
    success of the whole sequence (`metrics.success` of the final state against the rest
    shape) and False when the simulator flagged an instability.

    Returns:
      (records: list of dicts of `mfjax.dataset.format` fields,
       stats: dict with counts "records", "success", "unstable", "dropped_nonfinite").
    """
    from mfjax.dataset import format as fmt
    from mfjax.language import sample_instruction  # only needed when generating

    spec = prep.spec
    records = []
    stats = {"records": 0, "success": 0, "unstable": 0, "dropped_nonfinite": 0}
    for b, g in enumerate(prep.garments):
        gi = spec.garment_indices[b]
        v = g.num_vertices
        pvec = np.asarray(g.params["vector"], np.float32).reshape(NUM_PARAMS)
        for q, seq in enumerate(spec.sequences):
            stages = out.stages[q]
            final = out.final[q][b, :v]
            bits = int(out.error_bits[q][b])
            finite = bool(np.all(np.isfinite(final))) and all(
                np.all(np.isfinite(st["trajectory"][b])) and np.all(np.isfinite(st["grasp_paths"][b]))
                for st in stages)
            if not finite:
                stats["dropped_nonfinite"] += len(seq)
                continue
            # With every position finite, the NONFINITE bit means the speed clamp engaged
            # somewhere (a fast correction, e.g. when a gripper lifts a stack); it is
            # counted, but the fold is judged by its result.
            unstable = bool(bits & sim.NONFINITE)
            ok = bool(metrics.success(spec.category, g.vertices, final))
            stats["unstable"] += len(seq) * unstable
            stats["success"] += len(seq) * ok
            for s, side in enumerate(seq):
                st = stages[s]
                tid = task_id(spec.category, side)
                text = sample_instruction(tid, _rng(config, "text", spec.category, gi, q, s))
                records.append(fmt.stage_record(
                    trajectory=st["trajectory"][b], vertex_ids=prep.point_ids[b],
                    grasp_vertex_ids=st["grasp_vertex_ids"][b][:, :GRASP_CAPACITY],
                    grasp_paths=st["grasp_paths"][b], grasp_active=st["active"][b],
                    num_vertices=v, garment_id=garment_id(spec.category, gi), stage=s,
                    success=ok, params=pvec, category=spec.category, task_id=tid, text=text))
                if "full_trajectory" in st:
                    records[-1]["full_trajectory"] = st["full_trajectory"][b]
                    records[-1]["num_vertices"] = np.int32(v)
    stats["records"] = len(records)
    return records, stats


def generate_shard(config: GenConfig, spec: ShardSpec, params: np.ndarray | None = None,
                   sim_params: sim.SimParams | None = None, folder: ShardFolder | None = None):
    """Folds one shard's garments and returns (records, stats) (see `shard_records`)."""
    prep = prepare_shard(config, spec, params, sim_params)
    folder = folder or ShardFolder(config, sim_params)
    (out,) = folder.fold([prep])
    return shard_records(config, prep, out)


# ----------------------------------------------------------------------------- driver

def _prepare_job(config: GenConfig, spec: ShardSpec, params: np.ndarray,
                 sim_params: sim.SimParams | None) -> PreparedShard:
    # `params` holds the rows of the shard's garments only (small to pickle).
    full = np.zeros((max(spec.garment_indices) + 1, params.shape[1]), params.dtype)
    full[list(spec.garment_indices)] = params
    return prepare_shard(config, spec, full, sim_params)


def _finish_job(config: GenConfig, root: str, prep: PreparedShard, out: ShardOutput):
    from mfjax.dataset import ShardWriter, SplitRule
    records, stats = shard_records(config, prep, out)
    if not records:
        raise RuntimeError(
            f"shard {prep.spec.index} ({prep.spec.category} garments "
            f"{prep.spec.garment_indices[0]}..{prep.spec.garment_indices[-1]}): every "
            "garment's simulation produced non-finite values; the simulator is unstable "
            "for these garments (see SimParams)")
    writer = ShardWriter(root, config.to_json(), SplitRule(modulus=int(config.test_every)))
    writer.write(prep.spec.index, records)
    stats["retries"] = out.capacity_retries
    stats["collision_capacities"] = dict(out.collision_capacities)
    return prep.spec.index, stats


def _worker_init():
    import os
    os.environ["JAX_PLATFORMS"] = "cpu"


class _Inline:
    """The `multiprocessing.Pool` subset the driver uses, run in this process."""

    class _Done:
        def __init__(self, value):
            self._value = value

        def get(self):
            return self._value

        def ready(self):
            return True

    def apply_async(self, fn, args):
        return self._Done(fn(*args))

    def close(self):
        pass

    def join(self):
        pass


def _make_pool(workers: int):
    """`workers` spawned CPU-only processes (or the inline pool for 0)."""
    if workers <= 0:
        return _Inline()
    import multiprocessing
    import os
    # Workers must never take the accelerator: their JAX runs on the CPU. The environment
    # is inherited at spawn, before the worker imports jax.
    saved = {k: os.environ.get(k) for k in ("JAX_PLATFORMS", "XLA_FLAGS", "CUDA_VISIBLE_DEVICES")}
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["CUDA_VISIBLE_DEVICES"] = ""
    os.environ.pop("XLA_FLAGS", None)
    try:
        return multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _LineProgress:
    """tqdm's subset the driver uses, as one stderr line per update (no tqdm installed)."""

    def __init__(self, total: int, initial: int, desc: str):
        import time
        self.total, self.n, self.initial, self.desc = total, initial, initial, desc
        self.t0, self.postfix = time.time(), {}

    def update(self, k: int):
        import sys
        import time
        self.n += k
        dt = time.time() - self.t0
        rate = (self.n - self.initial) / max(dt, 1e-9)
        eta = (self.total - self.n) / rate if rate > 0 else float("inf")
        post = " ".join(f"{a}={b}" for a, b in self.postfix.items())
        print(f"{self.desc}: {self.n}/{self.total} traj, {rate:.2f} traj/s, elapsed {dt:.0f} s, "
              f"ETA {eta:.0f} s {post}", file=sys.stderr, flush=True)

    def set_postfix(self, **kw):
        self.postfix = kw

    def close(self):
        pass


def generate_dataset(config: GenConfig, root: str, *, sim_params: sim.SimParams | None = None,
                     process_index: int = 0, process_count: int = 1, workers: int = 0,
                     max_shards: int | None = None, progress: bool = True,
                     devices: Sequence[Any] | None = None) -> dict[str, Any]:
    """Generates this process's missing shards of a dataset into `root` (no manifest).

    Shard i belongs to process `i % process_count`. Host work (meshing, model building,
    metrics, writing) runs in `workers` CPU processes (0: in this one) while the devices
    fold; the devices fold `len(devices)` shards at a time. Shards already complete in
    `root` are skipped, so a killed run resumes. Call `finalize_dataset` once every
    process is done.

    Returns a summary dict: shards (this process's), to_do, made (records written now),
    stats (success / unstable / dropped counts of the shards made now), timings (seconds
    waiting for host preparation, folding on the devices, waiting for host finishing),
    collision_capacities (per shard made now: shard, category, the initial and final
    [cell, neighbour] self-collision capacities; a shard whose final ones are larger was
    redone with grown buffers, which costs a compilation), seconds.
    """
    import time

    from mfjax.dataset import ShardWriter, SplitRule

    if not 0 <= int(process_index) < int(process_count):
        raise ValueError(f"need 0 <= process_index < process_count, got {process_index}/{process_count}")
    shards = plan_shards(config)
    writer = ShardWriter(root, config.to_json(), SplitRule(modulus=int(config.test_every)))
    mine = [s for s in shards if s.index % int(process_count) == int(process_index)]
    todo = [s for s in mine if not writer.done(s.index)]
    if max_shards is not None:
        todo = todo[:int(max_shards)]
    folder = ShardFolder(config, sim_params, devices)
    params = {c: garment_params(config, c) for c in {s.category for s in todo}}
    total = sum(s.num_records for s in mine)
    done_before = sum(s.num_records for s in mine) - sum(s.num_records for s in todo)
    stats = {"records": 0, "success": 0, "unstable": 0, "dropped_nonfinite": 0, "retries": 0}
    timings = {"prepare_wait_s": 0.0, "fold_s": 0.0, "finish_wait_s": 0.0}
    capacities = []  # per shard made: the self-collision capacities it started and ended with
    bar = None
    if progress:
        desc = f"gen[{process_index}/{process_count}]" if process_count > 1 else "gen"
        try:
            from tqdm import tqdm
        except ImportError:  # a bare accelerator box: a plain line per shard instead
            bar = _LineProgress(total, done_before, desc)
        else:
            bar = tqdm(total=total, initial=done_before, unit="traj", dynamic_ncols=True,
                       desc=desc)
    t0 = time.time()
    pool = _make_pool(int(workers))
    try:
        d = folder.num_devices
        window = max(2 * d, int(workers))
        prep_jobs = []
        finish_jobs = []
        nxt = 0

        def submit_prep():
            nonlocal nxt
            while nxt < len(todo) and len(prep_jobs) < window:
                s = todo[nxt]
                prep_jobs.append(pool.apply_async(
                    _prepare_job, (config, s, params[s.category][list(s.garment_indices)], sim_params)))
                nxt += 1

        def collect(block: bool):
            while finish_jobs and (block or finish_jobs[0].ready()):
                index, st = finish_jobs.pop(0).get()
                for k in stats:
                    stats[k] += st.get(k, 0)
                capacities.append({"shard": index, "category": shards[index].category,
                                   **{k: list(v) for k, v in st["collision_capacities"].items()}})
                if bar is not None:
                    bar.update(st["records"] + st["dropped_nonfinite"])
                    made = stats["records"]
                    bar.set_postfix(traj_per_s=f"{made / max(time.time() - t0, 1e-9):.2f}",
                                    success=f"{stats['success'] / max(made, 1):.0%}")

        submit_prep()
        while prep_jobs:
            t = time.time()
            wave = [prep_jobs.pop(0).get() for _ in range(min(d, len(prep_jobs)))]
            timings["prepare_wait_s"] += time.time() - t
            submit_prep()  # meshing of the next waves overlaps this wave's fold
            t = time.time()
            outs = folder.fold(wave)
            timings["fold_s"] += time.time() - t
            for prep, out in zip(wave, outs):
                light = dataclasses.replace(prep, model=None)
                finish_jobs.append(pool.apply_async(_finish_job, (config, root, light, out)))
            t = time.time()
            collect(block=False)
            timings["finish_wait_s"] += time.time() - t
        t = time.time()
        collect(block=True)
        timings["finish_wait_s"] += time.time() - t
    finally:
        pool.close()
        pool.join()
        if bar is not None:
            bar.close()
    return {"shards": len(mine), "to_do": len(todo), "made": stats["records"], "stats": stats,
            "timings": timings, "collision_capacities": sorted(capacities, key=lambda c: c["shard"]),
            "seconds": time.time() - t0}


def missing_shards(config: GenConfig, root: str) -> list[int]:
    """Shard indices not yet present in `root` (a cheap check: complete directories only;
    `finalize_dataset` verifies the checksums)."""
    import json
    import os

    from mfjax.dataset import format as fmt
    sha = fmt.config_hash(json.loads(fmt.canonical_json(config.to_json())),
                          fmt.SplitRule(modulus=int(config.test_every)))
    missing = []
    for s in plan_shards(config):
        p = os.path.join(root, "shards", f"{s.index:05d}", "shard.json")
        try:
            with open(p, "rb") as f:
                if json.loads(f.read()).get("config_sha256") == sha:
                    continue
        except (OSError, ValueError):
            pass
        missing.append(s.index)
    return missing


def wait_for_shards(config: GenConfig, root: str, *, wait_timeout: float | None = None,
                    poll_seconds: float = 2.0, log=None) -> None:
    """Blocks until every shard of `config` is in `root` (other processes may still be
    writing theirs). Raises TimeoutError after `wait_timeout` seconds (None: forever)."""
    import time
    t0, last = time.time(), time.time()
    while True:
        missing = missing_shards(config, root)
        if not missing:
            return
        if wait_timeout is not None and time.time() - t0 > wait_timeout:
            raise TimeoutError(f"{root}: shards {missing[:20]} still missing after {wait_timeout:.0f} s")
        if log is not None and time.time() - last > 60:
            log(f"waiting for {len(missing)} shard(s) from other processes: {missing[:10]}")
            last = time.time()
        time.sleep(poll_seconds)


def finalize_dataset(config: GenConfig, root: str, *, wait_timeout: float | None = None,
                     poll_seconds: float = 2.0, log=None) -> dict[str, Any]:
    """Waits for every shard (`wait_for_shards`), verifies them and writes `manifest.json`;
    returns the manifest."""
    from mfjax.dataset import ShardWriter, SplitRule
    wait_for_shards(config, root, wait_timeout=wait_timeout, poll_seconds=poll_seconds, log=log)
    writer = ShardWriter(root, config.to_json(), SplitRule(modulus=int(config.test_every)))
    return writer.finalize(len(plan_shards(config)))
