"""Training and evaluation of the contact CVAE (`mfjax.models.contact_cvae`).

Same conventions as `mfjax.training.cvae`: the training records live on the devices
(replicated), a step moves only its record indices (`batch_indices(R, B, seed, t)`),
every random choice of step t comes from `fold_in(fold_in(key(seed), t), i)`, so a
resumed run repeats an uninterrupted one and D devices (batch sharded) equal one.

A training sample is one segment of a record: start frame s uniform in
[0, F - 2] (or 0 with probability `start0_prob`), end e = min(s + horizon, F - 1) (the closed loop feeds the observation and
the trajectory model's frame `horizon` = 10 steps ahead; near the stage end the segment
runs to the last frame). P = trajectory[s], P' = trajectory[e], the oracle grasp
points = the gripper positions at s, their motion = path[e] - path[s]. Augmentation:
rotation about the vertical through P's centroid by up to ±`rotation_deg` (P, P', grasp
points and motions alike) and height scaling.

Evaluation (`evaluate`): for each test record and each re-plan start in `eval_starts`
(0 and 10: the closed loop's steps), the 160-sample ensemble + selection picks one
contact per active gripper; a gripper is "hit" when a chosen contact lies within
`hit_radius` (3 cm) of its oracle grasp point, and "aligned" when the matched contact's
direction has cosine >= 0.9 with the oracle motion. The "w/o MF" ablation is scored the
same way.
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

from mfjax.training.optim import TrainState

from mfjax.control import contact as contact_sel
from mfjax.dataset.reader import absolute_roots
from mfjax.models import contact_cvae as cc
from mfjax.training import mesh as mesh_lib
from mfjax.training.checkpoint import CheckpointManager
from mfjax.training.config import JsonConfig
from mfjax.training.loop import run_steps
from mfjax.training.metrics import MetricsWriter
from mfjax.training.optim import make_optimizer, make_schedule
from mfjax.training.order import batch_indices


@dataclasses.dataclass(frozen=True)
class ContactTrainConfig(JsonConfig):
    """Optimisation, segment sampling, augmentation and bookkeeping (saved as JSON)."""

    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    decay: str = "cosine"
    weight_decay: float = 0.01
    clip_norm: float = 5.0
    seed: int = 0
    save_every: int = 500
    log_every: int = 50
    horizon: int = 10
    rotation_deg: float = 30.0
    height_scale: tuple[float, float] = (0.9, 1.1)
    min_motion: float = 1e-3   # metres; segments whose grippers move less carry no direction
    # Probability that a segment starts at frame 0, the state where the closed loop
    # chooses its contacts (later re-plans keep the held points); otherwise uniform.
    # 0 = uniform over [0, F - 2] (1 segment in F - 1 starts at 0).
    start0_prob: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.start0_prob <= 1.0:
            raise ValueError(f"ContactTrainConfig.start0_prob must be in [0, 1], got "
                             f"{self.start0_prob}")


# --------------------------------------------------------------------------- samples

def sample_segment(traj: jax.Array, paths: jax.Array, active: jax.Array, key: jax.Array,
                   tc: ContactTrainConfig) -> dict[str, jax.Array]:
    """A random, augmented training segment of one record (world units).

    Args:
      traj: float [F, N, 3]; paths: float [2, F, 3]; active: bool [2].

    Returns:
      `contact_cvae.segment_from_record`'s dict (points, target_points, grasp_points,
      grasp_motion, active).
    """
    f = traj.shape[0]
    k_s, k_r, k_h = jax.random.split(key, 3)
    start = jax.random.randint(k_s, (), 0, f - 1)
    if tc.start0_prob > 0:
        k_0 = jax.random.fold_in(k_s, 1)
        start = jnp.where(jax.random.uniform(k_0) < tc.start0_prob, 0, start)
    end = jnp.minimum(start + tc.horizon, f - 1)
    seg = cc.segment_from_record(traj, paths, active, start, end)
    moving = jnp.linalg.norm(seg["grasp_motion"], axis=-1) >= tc.min_motion
    seg["moving"] = active & moving
    if tc.rotation_deg > 0:
        a = jnp.deg2rad(tc.rotation_deg) * jax.random.uniform(k_r, (), minval=-1.0, maxval=1.0)
        c, s = jnp.cos(a), jnp.sin(a)
        rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pivot = jnp.mean(seg["points"], axis=0) * jnp.array([1.0, 1.0, 0.0])
        for k in ("points", "target_points", "grasp_points"):
            seg[k] = (seg[k] - pivot) @ rot.T + pivot
        seg["grasp_motion"] = seg["grasp_motion"] @ rot.T
    lo, hi = tc.height_scale
    if (lo, hi) != (1.0, 1.0):
        h = jax.random.uniform(k_h, (), minval=lo, maxval=hi)
        scale = jnp.array([1.0, 1.0, 1.0]).at[2].set(h)
        for k in ("points", "target_points", "grasp_points", "grasp_motion"):
            seg[k] = seg[k] * scale
    return seg


def segment_loss(params, config: cc.ContactConfig, seg: dict[str, jax.Array], key: jax.Array,
                 step: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Loss of one segment: targets from the oracle, then `contact_cvae.loss_fn`.

    The direction term only counts grippers that move (`seg["moving"]`); the heatmap
    covers every active gripper.
    """
    inputs = cc.prepare_inputs(seg["points"], seg["target_points"], config)
    heat, direction = cc.make_targets(seg["points"], seg["grasp_points"],
                                      seg["grasp_motion"], seg["active"], config)
    heat_moving, _ = cc.make_targets(seg["points"], seg["grasp_points"],
                                     seg["grasp_motion"], seg["moving"], config)
    return cc.loss_fn(params, config, inputs, heat, direction, key, step,
                      direction_weight=heat_moving)


@functools.partial(jax.jit, static_argnames=("model_config", "tc", "mesh"),
                   donate_argnums=(0,))
def train_step(state: TrainState, data: dict[str, jax.Array], idx: jax.Array, *,
               model_config: cc.ContactConfig, tc: ContactTrainConfig, mesh
               ) -> tuple[TrainState, dict]:
    """One optimisation step on the records `idx` [B] (sharded over `mesh`) of `data`
    (replicated: "traj" [R, F, N, 3], "paths" [R, 2, F, 3], "active" [R, 2])."""
    opt = make_optimizer(tc.lr, tc.steps, tc.warmup_steps, tc.weight_decay, tc.clip_norm,
                         tc.decay)
    sched = make_schedule(tc.lr, tc.steps, tc.warmup_steps, tc.decay)
    bsh = mesh_lib.batch_sharding(mesh)
    b = idx.shape[0]
    key = jax.random.fold_in(jax.random.key(tc.seed), state.step)
    keys = jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.arange(b))
    keys = jax.lax.with_sharding_constraint(keys, bsh)
    traj = jax.lax.with_sharding_constraint(data["traj"][idx], bsh)
    paths = data["paths"][idx]
    active = data["active"][idx]

    def one(params, traj, paths, active, key):
        k_seg, k_model = jax.random.split(key)
        seg = sample_segment(traj, paths, active, k_seg, tc)
        loss, terms = segment_loss(params, model_config, seg, k_model, state.step)
        return dict(terms, loss=loss)

    def loss_fn(params):
        terms = jax.vmap(one, (None, 0, 0, 0, 0))(params, traj, paths, active, keys)
        terms = {k: jnp.mean(v) for k, v in terms.items()}
        return terms["loss"], terms

    (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    terms["grad_norm"] = optax.global_norm(grads)
    terms["lr"] = sched(state.step)
    return TrainState(state.step + 1, params, opt_state), terms


def _load_records(data_root, split: str) -> dict[str, np.ndarray]:
    from mfjax.dataset import TrajectoryDataset
    ds = TrajectoryDataset(data_root, split)
    if len(ds) == 0:
        raise ValueError(f"{ds.root}: the {split!r} split is empty")
    return {"traj": np.asarray(ds.field("trajectory"), np.float32),
            "paths": np.asarray(ds.field("grasp_paths"), np.float32),
            "active": np.asarray(ds.field("grasp_active"), bool),
            "category": np.asarray(ds.category), "task_id": np.asarray(ds.task_id)}


def check_records(records: dict[str, np.ndarray], config: cc.ContactConfig,
                  batch_size: int | None = None) -> None:
    """ValueError naming the problem if the records cannot train / evaluate `config`."""
    traj, paths, active = records["traj"], records["paths"], records["active"]
    if traj.ndim != 4 or traj.shape[-1] != 3:
        raise ValueError(f"trajectories must be [R, F, N, 3], got {traj.shape}")
    r, f, n, _ = traj.shape
    if paths.shape != (r, 2, f, 3) or active.shape != (r, 2):
        raise ValueError(f"grasp_paths {paths.shape} / grasp_active {active.shape} do not "
                         f"match {r} records of {f} frames")
    if n < config.sa_levels[0].num_points:
        raise ValueError(f"clouds of {n} points are smaller than the model's first SA level "
                         f"({config.sa_levels[0].num_points} centres)")
    if not active.any(axis=1).all():
        bad = int(np.where(~active.any(axis=1))[0][0])
        raise ValueError(f"record {bad} has no active gripper: nothing to learn a contact from")
    if not np.isfinite(traj).all() or not np.isfinite(paths).all():
        raise ValueError("trajectories or grasp paths contain non-finite values")
    if batch_size is not None and r < batch_size:
        raise ValueError(f"{r} training records are fewer than the batch size {batch_size}")


def train(data_root: str | Path | None, workdir: str | Path, model_config: cc.ContactConfig,
          tc: ContactTrainConfig, devices: Sequence[jax.Device] | None = None,
          progress: bool = True, records: dict[str, np.ndarray] | None = None,
          on_step: Callable[[int, dict], None] | None = None,
          time_limit_s: float | None = None,
          init_from: str | Path | None = None) -> TrainState:
    """Trains (or resumes) a contact-model run in `workdir` on the train split of
    `data_root` (or on in-memory `records` with "traj", "paths", "active").

    `init_from`: a saved contact model (`cc.save_contact` stem, e.g. the shipped one)
    whose parameters start a fresh run (fine-tuning; its config must equal
    `model_config`). A run that resumes from its own checkpoint ignores it.

    With `time_limit_s`, training stops (checkpointed, exported) after the first step
    that ends past the limit; running again with the same settings resumes.

    Writes workdir/config.json, checkpoints/, metrics.jsonl and at the end
    workdir/contact.safetensors + contact.json.
    """
    workdir = Path(workdir)
    t0 = time.perf_counter()
    if records is None:
        records = _load_records(data_root, "train")
    check_records(records, model_config, tc.batch_size)
    load_s = time.perf_counter() - t0
    r = records["traj"].shape[0]
    mesh = mesh_lib.make_mesh(devices)
    mesh_lib.check_batch_size(tc.batch_size, mesh)
    data = mesh_lib.replicate({k: records[k] for k in ("traj", "paths", "active")}, mesh)
    opt = make_optimizer(tc.lr, tc.steps, tc.warmup_steps, tc.weight_decay, tc.clip_norm,
                         tc.decay)
    ckpt = CheckpointManager(workdir, save_every=tc.save_every)
    config = {"model": model_config.to_dict(), "train": tc.to_dict(),
              "data": absolute_roots(data_root) if data_root else "<memory>",
              "num_train_records": r}
    config.update(ckpt.start_record(init_from))
    ckpt.write_config(config, ignore=("data", "init_from"))
    metrics = MetricsWriter(workdir / "metrics.jsonl")
    if init_from is not None and ckpt.latest_step() is None:
        params, start_config = cc.load_contact(init_from)
        if start_config.architecture() != model_config.architecture():
            raise ValueError(f"init_from {init_from}: its ContactConfig's architecture "
                             f"differs from the run's ({start_config} vs {model_config}); "
                             f"only {cc.LOSS_FIELDS} may change")
        params = jax.tree.map(jnp.asarray, params)
    else:
        params = jax.jit(cc.init_params, static_argnums=(0, 2))(
            model_config, jax.random.key(tc.seed + 1), records["traj"].shape[2])
    state = TrainState(jnp.zeros((), jnp.int32), params, opt.init(params))
    state = jax.device_put(state, mesh_lib.replicated(mesh))
    restored = ckpt.restore(state)
    start = 0
    if restored is not None:
        state, start = restored
        metrics.truncate_after(start)
    else:
        metrics.write({"step": 0, "event": "start", "num_params": cc.num_params(params),
                       "devices": [str(d) for d in mesh.devices.flat], "num_records": r,
                       "load_s": load_s})
    bsh = mesh_lib.batch_sharding(mesh)
    def step_fn(state, step):
        idx = batch_indices(r, tc.batch_size, tc.seed, step).astype(np.int32)
        return train_step(state, data, jax.device_put(idx, bsh), model_config=model_config,
                          tc=tc, mesh=mesh)

    state = run_steps(state, step_fn, start=start, steps=tc.steps, batch_size=tc.batch_size,
                      log_every=tc.log_every, metrics=metrics, ckpt=ckpt, desc="train_contact",
                      bar_terms={"loss": "loss", "heat": "heat_mse", "dir": "dir_loss"},
                      progress=progress, time_limit_s=time_limit_s, on_step=on_step)
    cc.save_contact(workdir / "contact", jax.device_get(state.params), model_config,
                    metadata={"steps": int(state.step), "train": tc.to_dict()})
    ckpt.close()
    return state


# --------------------------------------------------------------------------- evaluation

@functools.lru_cache(maxsize=8)
def _eval_fn(config: cc.ContactConfig, selection: contact_sel.SelectionConfig,
             num_samples: int, num_grippers: int, ablation: bool):
    def one(params, points, target, key):
        mask = jnp.ones(points.shape[0], bool)
        if ablation:
            return contact_sel.select_without_model(points, target, key, num_grippers, mask,
                                                    num_samples, selection)
        return contact_sel.select_contacts(params, config, points, target, key, num_grippers,
                                           mask, num_samples, selection)
    return jax.jit(jax.vmap(one, (None, 0, 0, 0)))


def score_contacts(pos: np.ndarray, direction: np.ndarray, valid: np.ndarray,
                   grasp: np.ndarray, motion: np.ndarray, active: np.ndarray,
                   hit_radius: float, min_cos: float) -> dict[str, np.ndarray]:
    """Per (sample, gripper) hit / cosine, matching contacts to active grippers.

    Args:
      pos, direction: float [B, 2, 3]; valid: bool [B, 2] (chosen contacts).
      grasp, motion: float [B, 2, 3]; active: bool [B, 2] (oracle).

    Returns:
      dict of `dist` [B, 2] metres (inf where no contact), `cos` [B, 2], `hit`, `aligned`
      bool [B, 2]; entries of inactive grippers are to be ignored (`active`). Contacts
      are assigned to grippers by the cheaper of the two pairings (each contact once).
    """
    b = pos.shape[0]
    d = np.linalg.norm(pos[:, :, None] - grasp[:, None, :], axis=-1)  # [B, contact, gripper]
    d = np.where(valid[:, :, None], d, np.inf)
    d_id = np.stack([d[:, 0, 0], d[:, 1, 1]], 1)
    d_sw = np.stack([d[:, 1, 0], d[:, 0, 1]], 1)
    cost = lambda x: np.where(active, np.minimum(x, 10.0), 0.0).sum(1)
    swap = cost(d_sw) < cost(d_id)
    # With one active gripper, take whichever contact is nearer to it.
    one = active.sum(1) == 1
    g = np.argmax(active, axis=1)
    best_c = np.argmin(d[np.arange(b), :, g], axis=1)
    which = np.where(swap[:, None], [[1, 0]], [[0, 1]])  # contact index per gripper
    which = np.where(one[:, None], best_c[:, None], which)
    dist = np.stack([d[np.arange(b), which[:, k], k] for k in range(2)], 1)
    m = motion / np.maximum(np.linalg.norm(motion, axis=-1, keepdims=True), 1e-9)
    chosen_dir = np.take_along_axis(direction, which[:, :, None], axis=1)
    cos = np.sum(chosen_dir * m, axis=-1)
    return {"dist": dist, "cos": cos, "hit": dist <= hit_radius, "aligned": cos >= min_cos}


def evaluate(params, config: cc.ContactConfig, data_root: str | Path | None = None,
             split: str = "test", records: dict[str, np.ndarray] | None = None,
             starts: Sequence[int] = (0, 10), horizon: int = 10, num_samples: int = 160,
             selection: contact_sel.SelectionConfig = contact_sel.SelectionConfig(),
             batch_size: int = 16, seed: int = 0, hit_radius: float = 0.03,
             min_cos: float = 0.9, max_records: int | None = None,
             ablation: bool = False) -> dict[str, Any]:
    """Held-out contact accuracy of the model (or of the "w/o MF" ablation).

    For every record, start s in `starts` and its segment end min(s + horizon, F - 1),
    the selection gets P = frame s, P' = frame end, num_grippers = the record's active
    grippers, and an all-True region mask. Returns {"overall": {...}, "by_category":
    {...}, "by_task": {...}, "by_start": {...}} with `hit_rate` (a contact within
    `hit_radius` metres of the gripper's position at s), `aligned_rate` (cosine >=
    `min_cos` with the gripper's motion, over grippers that move), `both_rate` (hit and
    aligned), median distance and cosine, and counts (per active gripper).

    Start 0 is where the closed loop chooses its contacts (later re-plans keep the held
    points); start 10 is mid-fold (the cloth lifted, the grippers in the air).

    `max_records` takes that many records evenly spaced over the split (the split is
    ordered by category: its first 300 of 424 records held no pants at all).
    """
    if records is None:
        records = _load_records(data_root, split)
    traj, paths, active = records["traj"], records["paths"], records["active"]
    total = traj.shape[0]
    if max_records is None or int(max_records) >= total:
        chosen = np.arange(total)
    else:
        chosen = np.unique(np.linspace(0, total - 1, int(max_records)).round().astype(int))
    n = len(chosen)
    f = traj.shape[1]
    rows = [(int(i), s) for i in chosen for s in starts if s < f - 1]
    row_id = {r: j for j, r in enumerate(rows)}
    out = {k: [] for k in ("dist", "cos", "active", "moving", "row")}
    for ng in (1, 2):
        sel_rows = [r for r in rows if int(active[r[0]].sum()) == ng]
        fn = _eval_fn(config, selection, num_samples, ng, ablation)
        for c0 in range(0, len(sel_rows), batch_size):
            chunk = sel_rows[c0:c0 + batch_size]
            pad = chunk + [chunk[0]] * (batch_size - len(chunk))
            i = np.array([r[0] for r in pad])
            s = np.array([r[1] for r in pad])
            e = np.minimum(s + horizon, f - 1)
            p, t = traj[i, s], traj[i, e]
            keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.key(seed), j))(
                jnp.asarray([row_id[r] for r in pad]))
            res = jax.device_get(fn(params, jnp.asarray(p), jnp.asarray(t), keys))
            grasp = paths[i, :, s]
            motion = paths[i, :, e] - grasp
            sc = score_contacts(np.asarray(res.position), np.asarray(res.direction),
                                np.asarray(res.valid), grasp, motion, active[i],
                                hit_radius, min_cos)
            k = len(chunk)
            out["dist"].append(sc["dist"][:k])
            out["cos"].append(sc["cos"][:k])
            out["active"].append(active[i][:k])
            out["moving"].append((np.linalg.norm(motion, axis=-1) >= 1e-3)[:k] & active[i][:k])
            out["row"] += chunk
    dist = np.concatenate(out["dist"]) if out["dist"] else np.zeros((0, 2))
    cos = np.concatenate(out["cos"]) if out["cos"] else np.zeros((0, 2))
    act = np.concatenate(out["active"]) if out["active"] else np.zeros((0, 2), bool)
    mov = np.concatenate(out["moving"]) if out["moving"] else np.zeros((0, 2), bool)
    cats = np.array([str(records["category"][r[0]]) for r in out["row"]]) \
        if "category" in records else np.array(["?"] * len(out["row"]))
    tasks = np.array([str(records["task_id"][r[0]]) for r in out["row"]]) \
        if "task_id" in records else cats
    row_start = np.array([r[1] for r in out["row"]], int)

    def summary(rmask):
        a = act & rmask[:, None]
        m = mov & rmask[:, None]
        hit = dist <= hit_radius
        al = cos >= min_cos
        return {"hit_rate": float(hit[a].mean()) if a.any() else float("nan"),
                "aligned_rate": float(al[m].mean()) if m.any() else float("nan"),
                "both_rate": float((hit & al)[m].mean()) if m.any() else float("nan"),
                "median_dist_m": float(np.median(dist[a])) if a.any() else float("nan"),
                "median_cos": float(np.median(cos[m])) if m.any() else float("nan"),
                "grippers": int(a.sum()), "moving_grippers": int(m.sum()),
                "segments": int(rmask.sum())}

    allm = np.ones(len(out["row"]), bool)
    return {"split": split, "ablation": ablation, "num_records": n, "starts": list(starts),
            "horizon": horizon, "num_samples": num_samples, "hit_radius_m": hit_radius,
            "min_cos": min_cos, "overall": summary(allm),
            "by_category": {c: summary(cats == c) for c in sorted(set(cats.tolist()))},
            "by_task": {t: summary(tasks == t) for t in sorted(set(tasks.tolist()))},
            "by_start": {str(s): summary(row_start == s) for s in sorted(set(row_start.tolist()))}}


def records_from_list(recs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """In-memory records (e.g. `mfjax.dataset.synthetic_records`) in `train`'s layout."""
    return {"traj": np.stack([r["trajectory"] for r in recs]).astype(np.float32),
            "paths": np.stack([r["grasp_paths"] for r in recs]).astype(np.float32),
            "active": np.stack([r["grasp_active"] for r in recs]).astype(bool),
            "category": np.array([r["category"] for r in recs]),
            "task_id": np.array([r["task_id"] for r in recs])}
