"""Training and evaluation of the trajectory CVAE (`mfjax.models.trajectory_cvae`).

The whole training set lives on the devices (replicated; a few thousand trajectories of
2048 points x 21 frames are a few GB), so a step moves only the batch's record indices
to the devices: the batch of step t is `batch_indices(R, B, seed, t)`, its augmentation
and paraphrase keys are `fold_in(fold_in(key(seed), t), i)` for sample i. Everything a
step uses is a function of (seed, t), so a resumed run repeats an uninterrupted one and a
run on D devices (batch sharded, parameters replicated) equals a run on one.

Loss (normalised frame, per sample): mean squared error of the F future frames' offsets
+ beta * KL(q(z | P, T, L) || N(0, I)) (summed over the latent) + chamfer_weight *
Chamfer distance of the final frame; averaged over the batch.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mfjax.dataset.reader import absolute_roots
from mfjax.training.optim import TrainState

from mfjax.models.trajectory_cvae import (CVAEConfig, TrajectoryCVAE, init_params,
                                          normalize, num_params, sample_trajectory)
from mfjax.training import mesh as mesh_lib
from mfjax.training.camera_aug import camera_augment, fill_from_visible
from mfjax.training.checkpoint import CheckpointManager
from mfjax.training.config import JsonConfig
from mfjax.training.loop import run_steps
from mfjax.training.metrics import MetricsWriter
from mfjax.training.optim import make_optimizer, make_schedule
from mfjax.training.order import batch_indices


@dataclasses.dataclass(frozen=True)
class TrainConfig(JsonConfig):
    """Optimisation, augmentation and bookkeeping of a CVAE run (saved as JSON).

    Augmentation (DESIGN.md): with probability `start_frame_prob` the trajectory starts
    at a random frame in [1, max_start_frame] and is padded with its last frame; with
    probability `occlusion_prob` a ball (centre: a random point, radius up to
    `occlusion_max_fraction` of the cloud's extent) is cut out of the observation and its
    points are replaced by copies of random visible points (N stays static and every slot
    keeps a real trajectory); rotation about the vertical through the centroid by up to
    ±`rotation_deg`; heights scaled by a factor in `height_scale`. With probability
    `camera_prob` (default 0: off) the observation is what the top-down D435 sees
    (`training.camera_aug`: points under other layers replaced, depth noise), applied
    after the start frame is chosen.

    `motion_weight` (gamma, default 0: the plain mean) weights each point's squared error
    by 1 + gamma * |its final offset| / |the largest final offset|, normalised to mean 1
    over the points: the few points that fold (a sleeve, a leg) otherwise weigh little
    against the many that stay, and the plan stops short with them (`grasp_reach`).
    """

    steps: int = 4000
    batch_size: int = 32
    lr: float = 6e-4
    warmup_steps: int = 200
    decay: str = "cosine"
    weight_decay: float = 0.01
    clip_norm: float = 5.0
    beta_kl: float = 0.01
    chamfer_weight: float = 0.0
    seed: int = 0
    save_every: int = 500
    log_every: int = 50
    max_start_frame: int = 15
    start_frame_prob: float = 0.5
    occlusion_prob: float = 0.5
    occlusion_max_fraction: float = 1.0 / 6.0
    rotation_deg: float = 30.0
    height_scale: tuple[float, float] = (0.9, 1.1)
    paraphrase: bool = True
    camera_prob: float = 0.0
    motion_weight: float = 0.0


# --------------------------------------------------------------------------- augmentation

def augment(traj: jax.Array, key: jax.Array, tc: TrainConfig) -> jax.Array:
    """One trajectory [M, N, 3] (world frame) -> an augmented one of the same shape."""
    m, n, _ = traj.shape
    k_s, k_sf, k_o, k_oc, k_or, k_ov, k_r, k_h = jax.random.split(key, 8)
    # Random start frame, padded with the last frame.
    if tc.max_start_frame > 0 and tc.start_frame_prob > 0:
        s = jax.random.randint(k_sf, (), 1, min(tc.max_start_frame, m - 1) + 1)
        s = jnp.where(jax.random.uniform(k_s) < tc.start_frame_prob, s, 0)
        traj = traj[jnp.minimum(s + jnp.arange(m), m - 1)]
    # What the top-down camera sees of the observation (hidden points replaced by copies
    # of visible ones with their own futures, depth noise): `camera_aug`.
    if tc.camera_prob > 0:
        traj = camera_augment(traj, jax.random.fold_in(key, 8), tc.camera_prob)
    # Ball occlusion of the observation; occluded slots copy random visible points.
    if tc.occlusion_prob > 0 and tc.occlusion_max_fraction > 0:
        p0 = traj[0]
        extent = jnp.max(jnp.max(p0, axis=0) - jnp.min(p0, axis=0))
        centre = p0[jax.random.randint(k_oc, (), 0, n)]
        radius = jax.random.uniform(k_or) * tc.occlusion_max_fraction * extent
        occluded = jnp.linalg.norm(p0 - centre, axis=-1) < radius
        occluded = occluded & (jax.random.uniform(k_o) < tc.occlusion_prob)
        occluded = occluded & (jnp.sum(~occluded) > 0)
        # Uniform donors among the visible points.
        traj = traj[:, fill_from_visible(k_ov, ~occluded)]
    # Rotation about the vertical axis through the frame-0 centroid.
    if tc.rotation_deg > 0:
        a = jnp.deg2rad(tc.rotation_deg) * jax.random.uniform(k_r, (), minval=-1.0, maxval=1.0)
        c, s_ = jnp.cos(a), jnp.sin(a)
        rot = jnp.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        pivot = jnp.mean(traj[0], axis=0) * jnp.array([1.0, 1.0, 0.0])
        traj = (traj - pivot) @ rot.T + pivot
    lo, hi = tc.height_scale
    if (lo, hi) != (1.0, 1.0):
        h = jax.random.uniform(k_h, (), minval=lo, maxval=hi)
        traj = traj * jnp.array([1.0, 1.0, 1.0]).at[2].set(h)
    return traj


# --------------------------------------------------------------------------- losses

def chamfer(a: jax.Array, b: jax.Array) -> jax.Array:
    """Symmetric Chamfer distance of clouds [N, 3], [K, 3]: the mean of the two mean
    nearest-neighbour Euclidean distances (units of the inputs)."""
    d2 = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    d_ab = jnp.sqrt(jnp.maximum(jnp.min(d2, axis=1), 1e-12))
    d_ba = jnp.sqrt(jnp.maximum(jnp.min(d2, axis=0), 1e-12))
    return 0.5 * (jnp.mean(d_ab) + jnp.mean(d_ba))


def sample_loss(params, model: TrajectoryCVAE, tc: TrainConfig, traj: jax.Array,
                text: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
    """Loss terms of one (already augmented) world-frame trajectory [M, N, 3]."""
    p0 = traj[0]
    pn, _, scale = normalize(p0)
    target = (traj[1:] - p0[None]) / scale
    pred, mu, logvar = model.apply(params, pn, target, text, key)
    if tc.motion_weight > 0:
        moved = jnp.linalg.norm(target[-1], axis=-1)  # [N]
        w = 1.0 + tc.motion_weight * moved / jnp.maximum(jnp.max(moved), 1e-9)
        w = w / jnp.mean(w)
        mse = jnp.mean((pred - target) ** 2 * w[None, :, None])
    else:
        mse = jnp.mean((pred - target) ** 2)
    kl = -0.5 * jnp.sum(1.0 + logvar - mu ** 2 - jnp.exp(logvar))
    out = {"mse": mse, "kl": kl}
    loss = mse + tc.beta_kl * kl
    if tc.chamfer_weight > 0:
        cd = chamfer(pn + pred[-1], pn + target[-1])
        out["chamfer"] = cd
        loss = loss + tc.chamfer_weight * cd
    out["loss"] = loss
    return out


# --------------------------------------------------------------------------- text pools

@dataclasses.dataclass
class TextPool:
    """Embeddings of candidate instructions per record group.

    table: float32 [U, D] unique texts' embeddings; cand: int32 [G, C] rows of `table`
    per group (padded by repeating); count: int32 [G]; group_of_record: int32 [R].
    """

    table: np.ndarray
    cand: np.ndarray
    count: np.ndarray
    group_of_record: np.ndarray
    texts: list[str]


def seen_phrasings(task_id: str) -> list[str] | None:
    """Seen paraphrases of a known task id (from `mfjax.language`), else None."""
    from mfjax.language import instructions
    if task_id not in instructions.TASK_IDS:
        return None
    return instructions.all_phrasings(task_id, "seen")


def build_text_pool(task_ids: Sequence[str], texts: Sequence[str],
                    embed: Callable[[list[str]], np.ndarray], paraphrase: bool) -> TextPool:
    """With `paraphrase`, records of a known task draw from all its seen phrasings (plus
    the record's own text); otherwise every record uses its own text."""
    groups: dict[Any, list[str]] = {}
    group_key = []
    for t, x in zip(task_ids, texts):
        t, x = str(t), str(x)
        phr = seen_phrasings(t) if paraphrase else None
        gk = ("task", t) if phr is not None else ("text", x)
        if gk not in groups:
            groups[gk] = list(dict.fromkeys((phr or []) + [x]))
        elif x not in groups[gk]:
            groups[gk].append(x)
        group_key.append(gk)
    order = list(groups)
    uniq = list(dict.fromkeys(s for g in order for s in groups[g]))
    row = {s: i for i, s in enumerate(uniq)}
    table = np.asarray(embed(uniq), np.float32)
    if table.ndim != 2 or table.shape[0] != len(uniq):
        raise ValueError(f"encoder returned shape {table.shape} for {len(uniq)} texts")
    width = max(len(groups[g]) for g in order)
    cand = np.zeros((len(order), width), np.int32)
    count = np.zeros((len(order),), np.int32)
    for gi, g in enumerate(order):
        rows = [row[s] for s in groups[g]]
        cand[gi] = rows + [rows[0]] * (width - len(rows))
        count[gi] = len(rows)
    gidx = {g: i for i, g in enumerate(order)}
    return TextPool(table, cand, count, np.asarray([gidx[g] for g in group_key], np.int32),
                    uniq)


class EmbeddingTable:
    """`encode(texts)` from a precomputed .npz (`texts` [U] str, `embeddings` [U, D]),
    optionally falling back to an encoder for texts not in the file."""

    def __init__(self, path: str | Path | None = None, fallback=None):
        self.lookup: dict[str, np.ndarray] = {}
        self.fallback = fallback
        if path is not None:
            z = np.load(path, allow_pickle=False)
            for t, e in zip(z["texts"].tolist(), z["embeddings"]):
                self.lookup[str(t)] = np.asarray(e, np.float32)
        dims = {v.shape[0] for v in self.lookup.values()}
        self.dim = dims.pop() if dims else int(getattr(fallback, "dim", 0))
        self.name = f"table:{path}" if path else getattr(fallback, "name", "none")

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        texts = [str(t) for t in texts]
        missing = [t for t in texts if t not in self.lookup]
        if missing:
            if self.fallback is None:
                raise ValueError(f"no embedding for {len(missing)} texts, e.g. {missing[0]!r}; "
                                 f"precompute them with experiments.train_cvae "
                                 f"--export-embeddings")
            for t, e in zip(missing, np.asarray(self.fallback.encode(missing), np.float32)):
                self.lookup[t] = e
        return np.stack([self.lookup[t] for t in texts]) if texts else \
            np.zeros((0, self.dim), np.float32)


def default_text_encoder(embeddings: str | Path | None = None):
    """The embedding source of the scripts: a precomputed table if given, else MiniLM
    (with the on-disk cache)."""
    if embeddings is not None:
        return EmbeddingTable(embeddings)
    from mfjax.language import CachedEncoder, default_encoder
    return CachedEncoder(default_encoder())


# --------------------------------------------------------------------------- training

@functools.partial(jax.jit, static_argnames=("model_config", "tc", "mesh"),
                   donate_argnums=(0,))
def train_step(state: TrainState, data: dict[str, jax.Array], idx: jax.Array, *,
               model_config: CVAEConfig, tc: TrainConfig, mesh) -> tuple[TrainState, dict]:
    """One optimisation step on the records `idx` [B] (sharded over `mesh`) of `data`
    (replicated: "traj" [R, M, N, 3], "group" [R], "cand" [G, C], "count" [G],
    "table" [U, D]). Module-level and keyed by static configs, so every trainer with the
    same configs, shapes and mesh shares one compilation."""
    model = TrajectoryCVAE(model_config)
    opt = make_optimizer(tc.lr, tc.steps, tc.warmup_steps, tc.weight_decay, tc.clip_norm,
                         tc.decay)
    sched = make_schedule(tc.lr, tc.steps, tc.warmup_steps, tc.decay)
    bsh = mesh_lib.batch_sharding(mesh)
    b = idx.shape[0]
    key = jax.random.fold_in(jax.random.key(tc.seed), state.step)
    keys = jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.arange(b))
    keys = jax.lax.with_sharding_constraint(keys, bsh)
    traj = jax.lax.with_sharding_constraint(data["traj"][idx], bsh)
    groups = data["group"][idx]

    def one(params, traj, key, group):
        k_aug, k_txt, k_model = jax.random.split(key, 3)
        j = jax.random.randint(k_txt, (), 0, data["count"][group])
        text = data["table"][data["cand"][group, j]]
        return sample_loss(params, model, tc, augment(traj, k_aug, tc), text, k_model)

    def loss_fn(params):
        terms = jax.vmap(one, (None, 0, 0, 0))(params, traj, keys, groups)
        terms = {k: jnp.mean(v) for k, v in terms.items()}
        return terms["loss"], terms

    (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    terms["grad_norm"] = optax.tree.norm(grads)
    terms["lr"] = sched(state.step)
    return TrainState(state.step + 1, params, opt_state), terms


@dataclasses.dataclass
class Trainer:
    """Data on the devices + the step for one (model config, train config, mesh)."""

    model_config: CVAEConfig
    train_config: TrainConfig
    mesh: Any
    optimizer: optax.GradientTransformation
    data: dict[str, jax.Array]
    num_records: int

    def batch(self, step: int) -> jax.Array:
        idx = batch_indices(self.num_records, self.train_config.batch_size,
                            self.train_config.seed, step).astype(np.int32)
        return jax.device_put(idx, mesh_lib.batch_sharding(self.mesh))

    def step(self, state: TrainState, step: int) -> tuple[TrainState, dict]:
        """Runs step number `step` (0-based; must equal state.step)."""
        # Bookkeeping fields do not change the step: keep them out of the compile key.
        tc = dataclasses.replace(self.train_config, save_every=1, log_every=1)
        return train_step(state, self.data, self.batch(step), model_config=self.model_config,
                          tc=tc, mesh=self.mesh)


def make_trainer(model_config: CVAEConfig, tc: TrainConfig, trajectories: np.ndarray,
                 pool: TextPool, devices: Sequence[jax.Device] | None = None) -> Trainer:
    """Validates, builds the mesh and puts the data on the devices (replicated).

    trajectories: float32 [R, M, N, 3] world frame; pool: the records' text candidates.
    """
    r, m, n, _ = trajectories.shape
    c = model_config
    if (m, n) != (c.num_frames, c.num_points):
        raise ValueError(f"trajectories have {m} frames x {n} points, the model expects "
                         f"{c.num_frames} x {c.num_points}")
    if pool.table.shape[1] != c.text_dim:
        raise ValueError(f"text embeddings have size {pool.table.shape[1]}, the model's "
                         f"text_dim is {c.text_dim}")
    if len(pool.group_of_record) != r:
        raise ValueError("text pool and trajectories disagree on the record count")
    if r < tc.batch_size:
        raise ValueError(f"{r} training records are fewer than the batch size {tc.batch_size}")
    if tc.motion_weight < 0:
        raise ValueError(f"TrainConfig.motion_weight must be >= 0, got {tc.motion_weight}")
    mesh = mesh_lib.make_mesh(devices)
    mesh_lib.check_batch_size(tc.batch_size, mesh)
    data = {
        "traj": np.asarray(trajectories, np.float32),
        "group": pool.group_of_record, "cand": pool.cand, "count": pool.count,
        "table": pool.table,
    }
    data = mesh_lib.replicate(data, mesh)
    opt = make_optimizer(tc.lr, tc.steps, tc.warmup_steps, tc.weight_decay, tc.clip_norm,
                         tc.decay)
    return Trainer(c, tc, mesh, opt, data, r)


def init_state(trainer: Trainer, key: jax.Array | None = None,
               params: Any = None) -> TrainState:
    """A fresh train state: step 0, `params` (default: a random init) and their optimiser
    state, replicated over the trainer's mesh."""
    key = jax.random.key(trainer.train_config.seed + 1) if key is None else key
    params = init_params(trainer.model_config, key) if params is None else params
    state = TrainState(jnp.zeros((), jnp.int32), params, trainer.optimizer.init(params))
    return jax.device_put(state, mesh_lib.replicated(trainer.mesh))


def load_split(root, split: str):
    """The `split` records of `root` (a dataset directory or a sequence of them)."""
    from mfjax.dataset import TrajectoryDataset
    ds = TrajectoryDataset(root, split)
    if len(ds) == 0:
        raise ValueError(f"{ds.root}: the {split!r} split is empty")
    return ds


def train(data_root: str | Path | Sequence[str | Path], workdir: str | Path,
          model_config: CVAEConfig,
          tc: TrainConfig, encoder=None, devices: Sequence[jax.Device] | None = None,
          progress: bool = True, on_step: Callable[[int, dict], None] | None = None,
          extra_config: dict[str, Any] | None = None,
          max_seconds: float | None = None,
          init_from: str | Path | None = None) -> TrainState:
    """Trains (or resumes) a CVAE run in `workdir` on the train split of `data_root` (one
    dataset directory, or a sequence of them whose train splits are concatenated).

    `encoder.encode(texts) -> [U, D]` embeds the instructions (default MiniLM).
    `on_step(step, metrics)` is called after every step (step = steps done).
    `max_seconds`: stop early (checkpoint + export at the step reached) once this much
    wall time has passed since the start of the loop; a later call resumes from there.
    `init_from`: a saved CVAE (`models.checkpoint` stem, e.g. the shipped one) whose
    parameters start a fresh run (fine-tuning; its config must equal `model_config`). A
    run that resumes from its own checkpoint ignores it.
    Writes workdir/config.json, workdir/checkpoints/, workdir/metrics.jsonl and at the
    end workdir/cvae.safetensors + cvae.json (the exportable parameters).
    """
    from mfjax.models import checkpoint as model_ckpt
    workdir = Path(workdir)
    ds = load_split(data_root, "train")
    encoder = default_text_encoder() if encoder is None else encoder
    t0 = time.perf_counter()
    traj = ds.field("trajectory")
    pool = build_text_pool(ds.task_id, ds.text, encoder.encode, tc.paraphrase)
    load_s = time.perf_counter() - t0
    trainer = make_trainer(model_config, tc, traj, pool, devices)
    ckpt = CheckpointManager(workdir, save_every=tc.save_every)
    config = {"model": model_config.to_dict(), "train": tc.to_dict(),
              "data": absolute_roots(data_root), "num_train_records": len(ds),
              "text_encoder": getattr(encoder, "name", type(encoder).__name__)}
    config.update(ckpt.start_record(init_from))
    config.update(extra_config or {})
    ckpt.write_config(config, ignore=("data", "init_from"))
    metrics = MetricsWriter(workdir / "metrics.jsonl")
    start_params = None
    if init_from is not None and ckpt.latest_step() is None:
        start_params, start_config = model_ckpt.load_cvae(init_from)
        if start_config != model_config:
            raise ValueError(f"init_from {init_from}: its CVAEConfig differs from the run's "
                             f"({start_config} vs {model_config})")
    state = init_state(trainer, params=start_params)
    restored = ckpt.restore(state)
    start = 0
    if restored is not None:
        state, start = restored
        metrics.truncate_after(start)
    else:
        metrics.write({"step": 0, "event": "start", "num_params": num_params(state.params),
                       "devices": [str(d) for d in trainer.mesh.devices.flat],
                       "num_records": len(ds), "num_texts": len(pool.texts),
                       "load_s": load_s})
    state = run_steps(state, trainer.step, start=start, steps=tc.steps,
                      batch_size=tc.batch_size, log_every=tc.log_every, metrics=metrics,
                      ckpt=ckpt, desc="train_cvae", bar_terms={"loss": "loss", "mse": "mse"},
                      progress=progress, time_limit_s=max_seconds, on_step=on_step)
    model_ckpt.save_params(workdir / "cvae", jax.device_get(state.params), model_config,
                           metadata={"steps": int(state.step), "train": tc.to_dict()})
    ckpt.close()
    return state


# --------------------------------------------------------------------------- evaluation

def pick_phrasing(task_id: str, record_text: str, split: str, index: int, seed: int) -> str | None:
    """The instruction of a test record for a phrasing split: 'seen' -> the record's own
    text; 'unseen' -> a held-out paraphrase of its task (deterministic in index, seed),
    None for a task without an instruction set."""
    if split == "seen":
        return str(record_text)
    from mfjax.language import instructions
    if task_id not in instructions.TASK_IDS:
        return None
    phr = instructions.all_phrasings(task_id, "unseen")
    return phr[int(np.random.default_rng([seed, index]).integers(len(phr)))]


# Grasped points the oracle moves less than this (metres) are left out of the reach.
REACH_MIN_MOTION = 0.1


def grasp_reach(pred: jax.Array, gt: jax.Array, grasp_start: jax.Array,
                grasp_active: jax.Array, min_motion: float = REACH_MIN_MOTION):
    """How far a plan carries the grasped points, as a fraction of the oracle's motion.

    Each active grasp's point is the cloud point nearest the start of its path; its reach
    is the projection of the predicted displacement (last frame - frame 0) onto the
    oracle's, divided by the oracle's length: 1 = as far as the oracle, < 1 short of it.
    L2 errors average over all points, most of which barely move, and hide a plan that
    stops short with the few points that fold.

    Args:
      pred, gt: float [M, N, 3] predicted and oracle trajectories (frame 0 = the input).
      grasp_start: float [G, 3] where each grasp path starts; grasp_active: bool [G].
    Returns:
      (sum of the reaches float [], count int []) over the active grasps whose point the
      oracle moves at least `min_motion`.
    """
    j = jnp.argmin(jnp.sum((gt[0][None] - grasp_start[:, None]) ** 2, axis=-1), axis=-1)  # [G]
    u = gt[-1, j] - gt[0, j]
    v = pred[-1, j] - pred[0, j]
    uu = jnp.sum(u * u, axis=-1)
    ok = grasp_active & (uu >= min_motion ** 2)
    ratio = jnp.sum(u * v, axis=-1) / jnp.where(ok, uu, 1.0)
    return jnp.sum(jnp.where(ok, ratio, 0.0)), jnp.sum(ok.astype(jnp.int32))


@functools.lru_cache(maxsize=8)
def _metric_fn(config: CVAEConfig, z_scale: float):
    mid = min(10, config.num_frames - 1)

    def one(params, gt, text, key, grasp_start, grasp_active):
        pred = sample_trajectory(params, config, gt[0], text, key, z_scale)
        err = jnp.linalg.norm(pred - gt, axis=-1)  # [M, N] metres
        reach, count = grasp_reach(pred, gt, grasp_start, grasp_active)
        return {"l2_frame10": jnp.mean(err[mid]), "l2_frame20": jnp.mean(err[-1]),
                "chamfer_final": chamfer(pred[-1], gt[-1]), "reach_sum": reach,
                "reach_count": count}

    return jax.jit(jax.vmap(one, (None, 0, 0, 0, 0, 0)))


def evaluate(params, config: CVAEConfig, data_root: str | Path, encoder=None,
             split: str = "test", batch_size: int = 32, seed: int = 0,
             z_scale: float = 1.0, max_records: int | None = None) -> dict[str, Any]:
    """Held-out error of the CVAE on `split` of `data_root` (world units, metres).

    For every record and phrasing split ("seen": the record's own instruction; "unseen":
    a held-out paraphrase of its task), one trajectory is sampled from the prior
    (`z_scale` multiplies z; 0 = the mode) from the record's frame 0. Metrics: mean
    per-point L2 error at frame 10 and at the last frame (20), symmetric Chamfer distance
    of the last frame; `grasp_reach`, the mean over the counted `grasps` of how far the
    plan carries the oracle's grasped points (the function `grasp_reach`; 1 = all the way).
    Returns {"overall": {...}, "by_category": {cat: {phr: {...}}}, "by_phrasing": {phr:
    {...}}, "by_task": {task: {...}} (seen phrasings)} with means and counts.
    """
    ds = load_split(data_root, split)
    encoder = default_text_encoder() if encoder is None else encoder
    n = len(ds) if max_records is None else min(len(ds), int(max_records))
    task, text, cat = ds.task_id[:n], ds.text[:n], ds.category[:n]
    rows = []  # (record, phrasing split, text)
    for i in range(n):
        for ph in ("seen", "unseen"):
            t = pick_phrasing(str(task[i]), str(text[i]), ph, i, seed)
            if t is not None:
                rows.append((i, ph, t))
    uniq = list(dict.fromkeys(t for _, _, t in rows))
    table = np.asarray(encoder.encode(uniq), np.float32)
    row_of = {t: j for j, t in enumerate(uniq)}
    fn = _metric_fn(config, z_scale)
    means = ("l2_frame10", "l2_frame20", "chamfer_final")  # per row, averaged over rows
    results = {k: np.zeros(len(rows), np.float64) for k in means + ("reach_sum", "reach_count")}
    for s in range(0, len(rows), batch_size):
        chunk = rows[s:s + batch_size]
        pad = batch_size - len(chunk)
        rec = [r[0] for r in chunk] + [chunk[0][0]] * pad
        got = ds.get(np.asarray(rec), fields=["trajectory", "grasp_paths", "grasp_active"])
        emb = table[[row_of[r[2]] for r in chunk] + [row_of[chunk[0][2]]] * pad]
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(
            jnp.arange(s, s + batch_size))
        out = jax.device_get(fn(params, jnp.asarray(got["trajectory"]), jnp.asarray(emb), keys,
                                jnp.asarray(got["grasp_paths"][:, :, 0]),
                                jnp.asarray(got["grasp_active"])))
        for k in results:
            results[k][s:s + len(chunk)] = out[k][:len(chunk)]

    def summary(mask):
        d = {k: float(results[k][mask].mean()) if mask.any() else float("nan") for k in means}
        d["count"] = int(mask.sum())
        grasps = int(results["reach_count"][mask].sum())
        d["grasp_reach"] = float(results["reach_sum"][mask].sum() / grasps) if grasps else float("nan")
        d["grasps"] = grasps
        return d

    ph_arr = np.array([r[1] for r in rows])
    cat_arr = np.array([str(cat[r[0]]) for r in rows], dtype=object)
    task_arr = np.array([str(task[r[0]]) for r in rows], dtype=object)
    out = {"split": split, "num_records": n, "z_scale": z_scale, "seed": seed,
           "overall": summary(np.ones(len(rows), bool)),
           "by_phrasing": {p: summary(ph_arr == p) for p in ("seen", "unseen")},
           "by_category": {c: {p: summary((cat_arr == c) & (ph_arr == p))
                               for p in ("seen", "unseen")} for c in sorted(set(cat_arr.tolist()))},
           "by_task": {t: summary((task_arr == t) & (ph_arr == "seen"))
                       for t in sorted(set(task_arr.tolist()))}}
    # The trivial baseline: the garment does not move.
    still = {"l2_frame10": [], "l2_frame20": []}
    for s in range(0, n, 64):
        gt = ds.get(np.arange(s, min(n, s + 64)), fields=["trajectory"])["trajectory"]
        e = np.linalg.norm(gt - gt[:, :1], axis=-1)
        still["l2_frame10"].append(e[:, min(10, e.shape[1] - 1)].mean(-1))
        still["l2_frame20"].append(e[:, -1].mean(-1))
    out["still_baseline"] = {k: float(np.concatenate(v).mean()) for k, v in still.items()}
    return out
