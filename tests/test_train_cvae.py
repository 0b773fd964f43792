"""CVAE training: augmentation, overfitting, kill -> resume, 4-device sharding, eval."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.train_cvae import PRESETS, main as train_cvae_main
from mfjax.dataset import TrajectoryDataset, synthetic_records, write_dataset
from mfjax.training import batch_indices
from mfjax.training import cvae
from mfjax.training.checkpoint import CheckpointManager

REPO = Path(__file__).resolve().parents[1]

# The script's tiny preset with 8-dimensional text embeddings (BagOfWordsEncoder).
TINY = dataclasses.replace(PRESETS["tiny"], text_dim=8)
NO_AUG = dict(start_frame_prob=0.0, occlusion_prob=0.0, rotation_deg=0.0, height_scale=(1.0, 1.0))


class BagOfWordsEncoder:
    """A deterministic stand-in text encoder (hashed bag of words, unit norm) so these
    tests do not depend on the MiniLM weights; the language module tests MiniLM."""

    name, dim = "bow8", 8

    def encode(self, texts):
        out = np.zeros((len(texts), 8), np.float32)
        for i, t in enumerate(texts):
            for w in t.lower().replace(".", "").split():
                out[i, zlib.crc32(w.encode()) % 8] += 1
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-6)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cvae_data")
    write_dataset(str(root), synthetic_records(20, seed=0, num_points=128),
                  {"seed": 0, "generator": "synthetic"}, records_per_shard=8)
    return root


def test_augment_properties():
    rng = np.random.default_rng(0)
    traj = jnp.asarray(rng.normal(size=(21, 64, 3)).astype(np.float32))
    off = cvae.TrainConfig(**NO_AUG)
    np.testing.assert_array_equal(cvae.augment(traj, jax.random.key(0), off), traj)
    # Start frame: a shifted window padded by the last frame.
    tc = dataclasses.replace(off, start_frame_prob=1.0, max_start_frame=15)
    out = np.asarray(cvae.augment(traj, jax.random.key(1), tc))
    s = [k for k in range(1, 16) if np.array_equal(out[0], traj[k])]
    assert len(s) == 1
    np.testing.assert_array_equal(out[: 21 - s[0]], traj[s[0]:])
    np.testing.assert_array_equal(out[21 - s[0]:], np.broadcast_to(traj[-1], out[21 - s[0]:].shape))
    # Rotation about z: distances and heights are kept.
    tc = dataclasses.replace(off, rotation_deg=30.0)
    out = np.asarray(cvae.augment(traj, jax.random.key(2), tc))
    d = lambda x: np.linalg.norm(x[:, :, None] - x[:, None], axis=-1)
    np.testing.assert_allclose(d(out), d(np.asarray(traj)), atol=1e-4)
    np.testing.assert_allclose(out[..., 2], traj[..., 2], atol=1e-6)
    assert np.abs(out - traj).max() > 1e-3
    # Height scaling multiplies z by one factor in [0.9, 1.1].
    tc = dataclasses.replace(off, height_scale=(0.9, 1.1))
    out = np.asarray(cvae.augment(traj, jax.random.key(3), tc))
    ratio = out[..., 2] / np.asarray(traj[..., 2])
    assert 0.9 <= ratio.mean() <= 1.1 and np.ptp(ratio) < 1e-4
    np.testing.assert_array_equal(out[..., :2], traj[..., :2])
    # Occlusion: every slot holds the full trajectory of some visible input point.
    tc = dataclasses.replace(off, occlusion_prob=1.0, occlusion_max_fraction=0.5)
    flat = np.asarray(traj).transpose(1, 0, 2).reshape(64, -1)
    changed = 0
    for k in range(5):
        out = np.asarray(cvae.augment(traj, jax.random.key(10 + k), tc))
        src = [int(np.nonzero((flat == o).all(1))[0][0]) for o in out.transpose(1, 0, 2).reshape(64, -1)]
        changed += sum(i != j for i, j in enumerate(src))
        assert all(src[j] == j for j in src)  # donors are visible points (kept in place)
    assert changed > 0


def test_batch_order_is_deterministic():
    a = [batch_indices(10, 4, 3, t) for t in range(5)]
    b = [batch_indices(10, 4, 3, t) for t in range(5)]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # 2 batches per epoch, no repeats within an epoch.
    assert len(set(np.concatenate(a[:2]).tolist())) == 8
    assert not np.array_equal(a[0], batch_indices(10, 4, 4, 0))


# One training configuration for the overfitting, resume and sharding tests, so they
# share one compilation (save_every / log_every are not part of the compile key).
FIT = cvae.TrainConfig(steps=300, batch_size=8, lr=5e-3, warmup_steps=10, beta_kl=0.01,
                       save_every=100, log_every=10, paraphrase=False, **NO_AUG)


@pytest.fixture(scope="module")
def subset_root(data_root, tmp_path_factory):
    """8 training trajectories of the synthetic set, as a dataset of their own."""
    ds = TrajectoryDataset(str(data_root), "train")
    recs = [ds.get(i) for i in range(8)]
    for r in recs:
        r.pop("split")
    root = tmp_path_factory.mktemp("subset")
    write_dataset(str(root), recs, {"subset": 8}, split=None)
    return root


@pytest.fixture(scope="module")
def full_run(subset_root, tmp_path_factory):
    wd = tmp_path_factory.mktemp("full")
    state = cvae.train(subset_root, wd, TINY, FIT, encoder=BagOfWordsEncoder(), progress=False)
    return wd, jax.device_get(state)


def test_overfits_a_handful_of_trajectories(subset_root, full_run):
    """A tiny model fits 8 trajectories without augmentation: the normalised offset MSE
    falls below 15 % of predicting a still garment (the zero-initialised start)."""
    wd, _ = full_run
    log = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    first = next(r["mse"] for r in log if "mse" in r)
    last = np.mean([r["mse"] for r in log if "mse" in r][-3:])
    # Still-garment MSE on the training set, in the model's normalised units.
    traj = TrajectoryDataset(str(subset_root), "train").field("trajectory")
    p0 = traj[:, :1]
    scale = np.linalg.norm(p0 - p0.mean(2, keepdims=True), axis=-1).max(-1)[:, :, None, None]
    still = float(np.mean(((traj[:, 1:] - p0) / scale) ** 2))
    assert abs(first - still) < 0.25 * still  # the first steps start from a still garment
    assert last < 0.15 * still, (first, last, still)


def _params_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_kill_and_resume_equals_uninterrupted(subset_root, full_run, tmp_path):
    _, full = full_run
    enc = BagOfWordsEncoder()

    class Killed(Exception):
        pass

    def kill_at_150(step, _):
        if step == 150:  # checkpoint 100 is on disk, steps 101-150 are lost
            raise Killed

    with pytest.raises(Killed):
        cvae.train(subset_root, tmp_path / "cut", TINY, FIT, encoder=enc, progress=False,
                   on_step=kill_at_150)
    assert CheckpointManager(tmp_path / "cut").latest_step() == 100
    resumed = cvae.train(subset_root, tmp_path / "cut", TINY, FIT, encoder=enc, progress=False)
    assert int(resumed.step) == int(full.step) == 300
    _params_equal(full.params, resumed.params)
    _params_equal(full.opt_state, resumed.opt_state)
    steps = [json.loads(l).get("step") for l in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [0] + list(range(10, 301, 10))
    # The exported parameters load back with their config.
    from mfjax.models.checkpoint import load_cvae
    params, cfg = load_cvae(tmp_path / "cut" / "cvae")
    assert cfg == TINY
    _params_equal(params, full.params)
    # A different configuration in the same workdir is refused.
    with pytest.raises(ValueError, match="different configuration"):
        cvae.train(subset_root, tmp_path / "cut", TINY, dataclasses.replace(FIT, lr=2e-3),
                   encoder=enc, progress=False)


def _three_steps(root, devices):
    ds = TrajectoryDataset(str(root), "train")
    pool = cvae.build_text_pool(ds.task_id, ds.text, BagOfWordsEncoder().encode, False)
    tr = cvae.make_trainer(TINY, FIT, ds.field("trajectory"), pool, devices)
    st = cvae.init_state(tr)
    curve = []
    for t in range(3):
        st, terms = tr.step(st, t)
        curve.append([float(terms["loss"]), float(terms["grad_norm"])])
    ndev = len(jax.tree.leaves(st.params)[0].sharding.device_set)
    return jax.device_get(st.params), np.array(curve), ndev


def test_sharded_training_equals_single_device(subset_root, tmp_path):
    """4 forced host devices (batch sharded, parameters replicated) vs 1 device, 3 steps.

    The only difference is the order of the batch reduction, so loss and gradient norm
    agree to float rounding; parameters agree to 1e-3 (5 % of the 3-step update, 3 * lr):
    Adam divides by sqrt(v), which magnifies rounding on near-zero gradients."""
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(REPO / 'tests')!r})
        import jax, numpy as np
        from test_train_cvae import _three_steps
        assert len(jax.devices()) == 4, jax.devices()
        params, curve, ndev = _three_steps({str(subset_root)!r}, jax.devices())
        leaves = jax.tree.leaves(params)
        np.savez({str(tmp_path / "sharded.npz")!r}, curve=curve, ndev=ndev,
                 **{{f"p{{i}}": x for i, x in enumerate(leaves)}})
    """)
    # (appended: the test process's own XLA flags, tests/conftest.py, change rounding)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                                      + " --xla_force_host_platform_device_count=4").strip(),
               JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    params, curve, ndev = _three_steps(subset_root, jax.devices()[:1])
    assert ndev == 1
    z = np.load(tmp_path / "sharded.npz")
    assert int(z["ndev"]) == 4
    np.testing.assert_allclose(z["curve"][0], curve[0], rtol=1e-5)   # same parameters
    np.testing.assert_allclose(z["curve"], curve, rtol=1e-4)
    leaves = jax.tree.leaves(params)
    diff = max(float(np.abs(z[f"p{i}"] - x).max()) for i, x in enumerate(leaves))
    assert diff < 1e-3, diff


def test_evaluate_reports_categories_and_phrasings(data_root):
    params = jax.jit(cvae.init_params, static_argnums=0)(TINY, jax.random.key(0))
    res = cvae.evaluate(params, TINY, data_root, BagOfWordsEncoder())
    ds = TrajectoryDataset(str(data_root), "test")
    assert res["num_records"] == len(ds) > 0
    assert res["by_phrasing"]["seen"]["count"] == len(ds)
    assert res["by_phrasing"]["unseen"]["count"] == len(ds)
    assert set(res["by_category"]) == set(ds.category.tolist())
    # An untrained model (zero-initialised head) predicts a still garment: its error is
    # exactly the still baseline, computed independently in NumPy.
    assert abs(res["overall"]["l2_frame20"] - res["still_baseline"]["l2_frame20"]) < 1e-5
    assert abs(res["overall"]["l2_frame10"] - res["still_baseline"]["l2_frame10"]) < 1e-5
    assert res["overall"]["chamfer_final"] > 0
    # ... and carries no grasped point anywhere (reach 0), over grasps the oracle moves.
    assert res["overall"]["grasps"] > 0
    assert abs(res["overall"]["grasp_reach"]) < 1e-6
    assert set(res["by_task"]) == set(ds.task_id.tolist())
    assert sum(v["count"] for v in res["by_task"].values()) == len(ds)


def test_grasp_reach_against_numpy():
    rng = np.random.default_rng(3)
    gt = rng.normal(scale=0.3, size=(5, 40, 3)).astype(np.float32)
    starts = gt[0, [7, 19, 30]] + 1e-3  # near points 7, 19 and 30
    active = np.array([True, True, False])
    gt[-1, 19] = gt[0, 19] + 0.05  # moves under 0.1 m: left out
    pred = gt.copy()
    pred[-1] = gt[0] + 0.5 * (gt[-1] - gt[0]) + rng.normal(scale=0.02, size=(40, 3))

    def ref(pred, gt):
        tot, cnt = 0.0, 0
        for q, on in zip(starts, active):
            j = int(np.argmin(np.linalg.norm(gt[0] - q, axis=-1)))
            u = gt[-1, j] - gt[0, j]
            if not on or np.linalg.norm(u) < 0.1:
                continue
            tot += float(np.dot(u, pred[-1, j] - pred[0, j]) / np.dot(u, u))
            cnt += 1
        return tot, cnt

    for p in (gt, pred):
        got = cvae.grasp_reach(jnp.asarray(p), jnp.asarray(gt), jnp.asarray(starts),
                               jnp.asarray(active))
        want = ref(p, gt)
        assert int(got[1]) == want[1] == 1
        np.testing.assert_allclose(float(got[0]), want[0], rtol=1e-5)
    assert abs(float(cvae.grasp_reach(jnp.asarray(gt), jnp.asarray(gt), jnp.asarray(starts),
                                      jnp.asarray(active))[0]) - 1.0) < 1e-6


def test_motion_weighted_mse_against_numpy():
    from mfjax.models.trajectory_cvae import TrajectoryCVAE, normalize
    model = TrajectoryCVAE(TINY)
    params = jax.jit(cvae.init_params, static_argnums=0)(TINY, jax.random.key(0))
    # A non-zero head, so predictions differ from the (still) initial guess.
    params = jax.tree.map(lambda a: a + 0.01 * jnp.sin(jnp.arange(a.size).reshape(a.shape)),
                          params)
    rng = np.random.default_rng(5)
    traj = np.repeat(rng.normal(scale=0.2, size=(1, TINY.num_points, 3)), TINY.num_frames, 0)
    ramp = np.linspace(0, 1, TINY.num_frames)[:, None, None]
    traj[:, :10] += ramp * np.array([0.3, 0.0, 0.1])  # ten points fold, the rest stay
    traj = jnp.asarray(traj, jnp.float32)
    text, key = jnp.ones(TINY.text_dim), jax.random.key(2)
    pn, _, scale = normalize(traj[0])
    target = np.asarray((traj[1:] - traj[0][None]) / scale)
    # (jitted: op-by-op dispatch of the model costs tens of seconds on the CPU)
    pred = np.asarray(jax.jit(model.apply)(params, pn, jnp.asarray(target), text, key)[0])
    loss = lambda tc: jax.jit(lambda p, t, k: cvae.sample_loss(p, model, tc, t, text, k)["mse"])
    plain = loss(cvae.TrainConfig())(params, traj, key)
    np.testing.assert_allclose(float(plain), np.mean((pred - target) ** 2), rtol=1e-5)
    gamma = 3.0
    moved = np.linalg.norm(target[-1], axis=-1)
    w = 1.0 + gamma * moved / moved.max()
    w = w / w.mean()
    want = np.mean((pred - target) ** 2 * w[None, :, None])
    got = loss(cvae.TrainConfig(motion_weight=gamma))(params, traj, key)
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    assert not np.isclose(float(got), float(plain), rtol=1e-3)


def test_negative_motion_weight_is_refused():
    r = 8
    pool = cvae.TextPool(table=np.zeros((1, TINY.text_dim), np.float32),
                         cand=np.zeros((1, 1), np.int32), count=np.ones(1, np.int32),
                         group_of_record=np.zeros(r, np.int32), texts=["x"])
    traj = np.zeros((r, TINY.num_frames, TINY.num_points, 3), np.float32)
    with pytest.raises(ValueError, match="motion_weight"):
        cvae.make_trainer(TINY, cvae.TrainConfig(batch_size=r, motion_weight=-1.0), traj, pool)


def test_script_trains_and_evaluates(subset_root, data_root, full_run, tmp_path):
    """`python -m experiments.train_cvae` with precomputed embeddings: the same run as
    FIT gives the same parameters; --eval-only reproduces the evaluation."""
    from mfjax.language import TASK_IDS, all_phrasings
    texts = [t for task in TASK_IDS for sp in ("seen", "unseen") for t in all_phrasings(task, sp)]
    texts = list(dict.fromkeys(texts + TrajectoryDataset(str(data_root), "all").text.tolist()))
    npz = tmp_path / "emb.npz"
    np.savez(npz, texts=np.asarray(texts), embeddings=BagOfWordsEncoder().encode(texts))
    wd = tmp_path / "run"
    common = ["--data", str(subset_root), "--workdir", str(wd), "--embeddings", str(npz),
              "--no-progress", "--eval-split", "train"]
    assert train_cvae_main(common + [
        "--model", "tiny", "--model-override", '{"text_dim": 8}', "--steps", "300",
        "--batch-size", "8", "--lr", "5e-3", "--warmup-steps", "10", "--save-every", "100",
        "--log-every", "10", "--no-augment", "--no-paraphrase"]) == 0
    from mfjax.models.checkpoint import load_cvae
    params, cfg = load_cvae(wd / "cvae")
    assert cfg == TINY
    _params_equal(params, full_run[1].params)
    first = json.loads((wd / "eval.json").read_text())
    assert first["by_phrasing"]["seen"]["l2_frame20"] < 0.5 * first["still_baseline"]["l2_frame20"]
    assert train_cvae_main(common + ["--eval-only"]) == 0
    assert json.loads((wd / "eval.json").read_text()) == first
    cfg_json = json.loads((wd / "config.json").read_text())
    assert cfg_json["train"]["steps"] == 300 and cfg_json["text_encoder"].startswith("table:")


def test_time_limit_stops_with_a_checkpoint(subset_root, full_run, tmp_path):
    st = cvae.train(subset_root, tmp_path / "t", TINY, FIT, encoder=BagOfWordsEncoder(),
                    progress=False, max_seconds=0.0)
    assert int(st.step) == 1
    assert CheckpointManager(tmp_path / "t").latest_step() == 1
    assert (tmp_path / "t" / "cvae.safetensors").is_file()
    log = [json.loads(l) for l in (tmp_path / "t" / "metrics.jsonl").read_text().splitlines()]
    assert log[-1]["event"] == "stopped" and log[-1]["step"] == 1


def test_init_from_a_saved_cvae_fine_tunes_it(subset_root, full_run, tmp_path):
    """--init-from starts a fresh run from exported parameters: after one step the model
    is one optimiser step (<= lr per parameter, Adam) from the saved one, far nearer than
    a random init; a saved CVAE of another config is refused by name."""
    wd, trained = full_run
    st = cvae.train(subset_root, tmp_path / "ft", TINY, FIT, encoder=BagOfWordsEncoder(),
                    progress=False, max_seconds=0.0, init_from=wd / "cvae")
    assert int(st.step) == 1
    gap = lambda a, b: max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                           for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert gap(st.params, trained.params) <= 1.5 * FIT.lr
    # Resuming it needs no --init-from, and the run's config still records its start.
    st2 = cvae.train(subset_root, tmp_path / "ft", TINY, FIT, encoder=BagOfWordsEncoder(),
                     progress=False, max_seconds=0.0)
    assert int(st2.step) == 2
    assert CheckpointManager(tmp_path / "ft").read_config()["init_from"] == str(wd / "cvae")
    fresh = cvae.init_params(TINY, jax.random.key(FIT.seed + 1))
    assert gap(fresh, trained.params) > 20 * FIT.lr
    other = dataclasses.replace(TINY, latent_dim=TINY.latent_dim + 1)
    with pytest.raises(ValueError, match="init_from .* differs"):
        cvae.train(subset_root, tmp_path / "bad", other, FIT, encoder=BagOfWordsEncoder(),
                   progress=False, max_seconds=0.0, init_from=wd / "cvae")


def test_training_on_two_dataset_roots_reads_both(subset_root, data_root, tmp_path):
    """--data A,B trains on the union of the two train splits and records both roots."""
    from mfjax.training.cli import data_roots_arg
    assert data_roots_arg(f"{subset_root}, {data_root}") == [str(subset_root), str(data_root)]
    assert data_roots_arg(str(subset_root)) == str(subset_root)
    st = cvae.train([subset_root, data_root], tmp_path / "two", TINY, FIT,
                    encoder=BagOfWordsEncoder(), progress=False, max_seconds=0.0)
    assert int(st.step) == 1
    config = CheckpointManager(tmp_path / "two").read_config()
    assert config["data"] == [str(Path(subset_root).absolute()), str(Path(data_root).absolute())]
    assert config["num_train_records"] == (len(TrajectoryDataset(str(subset_root), "train"))
                                           + len(TrajectoryDataset(str(data_root), "train")))
