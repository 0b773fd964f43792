"""The trajectory CVAE: shapes, keys, vmap, normalisation, the posterior's use of the
trajectory, parameter budget, and checkpoints with name/shape checks."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.models import checkpoint as ckpt
from mfjax.models.pointnet2 import SALevel
from mfjax.models.trajectory_cvae import (CVAEConfig, TrajectoryCVAE, init_params,
                                          normalize, num_params, sample_trajectory)

TINY = CVAEConfig(num_points=128, text_dim=8, lang_dim=16, latent_dim=8, d_model=32,
                  num_heads=2, enc_layers=1, dec_layers=1, num_tokens=32,
                  sa_levels=(SALevel(32, 0.3, 8, (16, 32)), SALevel(8, 0.6, 8, (32, 32))),
                  global_mlp=(32, 32), fp_mlps=((32,), (32,), (32,)), head_mlp=(32,))


def _cloud(seed, n=128):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.3, 0.3, (n, 2))
    return np.concatenate([xy, np.full((n, 1), 0.002)], 1).astype(np.float32)


@pytest.fixture(scope="module")
def params():
    @jax.jit
    def make(key):
        p = init_params(TINY, key)
        # Perturb every weight (the output layer starts at zero: a still garment).
        leaves, tree = jax.tree.flatten(p)
        keys = jax.random.split(jax.random.key(1), len(leaves))
        leaves = [x + 0.05 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
        return jax.tree.unflatten(tree, leaves)

    return make(jax.random.key(0))


@pytest.fixture(scope="module")
def batched():
    return jax.jit(jax.vmap(sample_trajectory, in_axes=(None, None, 0, 0, 0)),
                   static_argnums=1)


def test_shapes_frame0_and_keys(params):
    pts, txt = _cloud(0), np.ones(8, np.float32)
    a = sample_trajectory(params, TINY, pts, txt, jax.random.key(3))
    assert a.shape == (21, 128, 3) and a.dtype == jnp.float32
    np.testing.assert_array_equal(a[0], pts)
    assert np.isfinite(np.asarray(a)).all()
    b = sample_trajectory(params, TINY, pts, txt, jax.random.key(3))
    np.testing.assert_array_equal(a, b)
    c = sample_trajectory(params, TINY, pts, txt, jax.random.key(4))
    assert float(jnp.abs(a[1:] - c[1:]).max()) > 1e-4
    # The mode (z = 0) differs from a prior sample but is deterministic.
    m1 = sample_trajectory(params, TINY, pts, txt, jax.random.key(3), 0.0)
    assert float(jnp.abs(m1 - a).max()) > 1e-5


def test_vmap_over_garments_and_keys(params, batched):
    pts = np.stack([_cloud(s) for s in range(3)])
    txt = np.random.default_rng(0).normal(size=(3, 8)).astype(np.float32)
    keys = jax.random.split(jax.random.key(0), 3)
    out = batched(params, TINY, pts, txt, keys)
    assert out.shape == (3, 21, 128, 3)
    for i in range(3):
        one = sample_trajectory(params, TINY, pts[i], txt[i], keys[i])
        np.testing.assert_allclose(out[i], one, atol=2e-5)


def test_world_frame_equivariance(params, batched):
    """The model sees the normalised cloud: translating / scaling the input translates /
    scales the output (an independent check of the de-normalisation)."""
    pts, txt = _cloud(1), np.full(8, 0.3, np.float32)
    key = jax.random.key(9)
    shift = np.array([0.7, -1.2, 0.05], np.float32)
    ins = np.stack([pts, pts + shift, pts * 2.0])
    out = batched(params, TINY, ins, np.stack([txt] * 3), jnp.stack([key] * 3))
    np.testing.assert_allclose(out[1], out[0] + shift, atol=2e-5)
    np.testing.assert_allclose(out[2], out[0] * 2.0, atol=2e-5)
    n, c, s = normalize(jnp.asarray(pts))
    assert abs(float(jnp.max(jnp.linalg.norm(n, axis=-1))) - 1.0) < 1e-5
    np.testing.assert_allclose(jnp.mean(n, 0), 0, atol=1e-6)


def test_text_changes_output(params):
    pts = _cloud(2)
    key = jax.random.key(0)
    a = sample_trajectory(params, TINY, pts, np.eye(8, dtype=np.float32)[0], key, 0.0)
    b = sample_trajectory(params, TINY, pts, np.eye(8, dtype=np.float32)[1], key, 0.0)
    assert float(jnp.abs(a - b).max()) > 1e-4


def test_posterior_reads_the_trajectory_across_tokens(params):
    """MetaFold's defect: its posterior ignored the ground truth. Here mu changes when the
    trajectory of points other than any single one changes, through attention."""
    model = TrajectoryCVAE(TINY)
    pts, _, _ = normalize(jnp.asarray(_cloud(3)))
    txt = jnp.ones(8)
    key = jax.random.key(0)

    @jax.jit
    def posterior(off):
        pred, mu, _ = model.apply(params, pts, off, txt, key)
        return pred, mu

    off = jnp.zeros((20, 128, 3))
    pred0, mu0 = posterior(off)
    pred1, mu1 = posterior(off.at[:, :, 2].set(jnp.linspace(0, 1, 20)[:, None]))
    assert float(jnp.abs(mu1 - mu0).max()) > 1e-3
    # ... and the decoder uses the latent: a different z gives a different prediction.
    assert float(jnp.abs(pred1 - pred0).max()) > 1e-5


def test_all_points_attention_variant():
    cfg = dataclasses.replace(TINY, num_tokens=0)
    p = jax.jit(init_params, static_argnums=0)(cfg, jax.random.key(0))
    out = jax.jit(sample_trajectory, static_argnums=1)(p, cfg, _cloud(0), np.ones(8, np.float32),
                                                        jax.random.key(0))
    assert out.shape == (21, 128, 3)
    # Zero-initialised head: an untrained model predicts a still garment.
    np.testing.assert_allclose(out, np.broadcast_to(out[0], out.shape), atol=1e-6)


def test_default_size_within_budget():
    shapes = jax.eval_shape(lambda k: init_params(CVAEConfig(), k), jax.random.key(0))
    n = num_params(shapes)
    assert 1_000_000 < n <= 4_000_000, n


def test_config_validation_and_json():
    with pytest.raises(ValueError, match="num_tokens"):
        dataclasses.replace(TINY, num_tokens=17)
    with pytest.raises(ValueError, match="divisible"):
        dataclasses.replace(TINY, num_heads=3)
    assert CVAEConfig.from_json(TINY.to_json()) == TINY
    with pytest.raises(ValueError, match="unknown"):
        CVAEConfig.from_dict({**TINY.to_dict(), "bogus": 1})
    shapes = jax.eval_shape(lambda k: init_params(TINY, k), jax.random.key(0))
    with pytest.raises(ValueError, match="text embedding"):
        jax.eval_shape(lambda p: sample_trajectory(p, TINY, _cloud(0), np.ones(5, np.float32),
                                                   jax.random.key(0)), shapes)
    with pytest.raises(ValueError, match="points must have shape"):
        jax.eval_shape(lambda p: sample_trajectory(p, TINY, _cloud(0, 100), np.ones(8, np.float32),
                                                   jax.random.key(0)), shapes)


def test_checkpoint_roundtrip_and_errors(params, tmp_path):
    ckpt.save_params(tmp_path / "m", params, TINY, metadata={"note": "test"})
    loaded, cfg = ckpt.load_cvae(tmp_path / "m")
    assert cfg == TINY
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    # bfloat16 storage: half the bytes, values within bf16 rounding.
    ckpt.save_params(tmp_path / "h", params, TINY, dtype="bfloat16")
    half, _ = ckpt.load_cvae(tmp_path / "h")
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(half)):
        np.testing.assert_allclose(a, b, rtol=1e-2, atol=1e-3)
    assert (tmp_path / "h.safetensors").stat().st_size < 0.6 * (tmp_path / "m.safetensors").stat().st_size
    # The same file against a different architecture: names and shapes are reported.
    other = dataclasses.replace(TINY, d_model=48, num_heads=2)
    with pytest.raises(ValueError, match=r"wrong shape .*dec_in/kernel: file \(59, 32\) vs model \(59, 48\)"):
        ckpt.load_params(tmp_path / "m", lambda k: init_params(other, k))
    deeper = dataclasses.replace(TINY, enc_layers=2)
    with pytest.raises(ValueError, match=r"missing 1\d* .*block_1"):
        ckpt.load_params(tmp_path / "m", lambda k: init_params(deeper, k))
    # A wrong config class, a corrupt file, a missing file.
    info = json.loads((tmp_path / "m.json").read_text())
    (tmp_path / "m.json").write_text(json.dumps({**info, "config_class": "ContactConfig"}))
    with pytest.raises(ValueError, match="not a CVAEConfig"):
        ckpt.load_cvae(tmp_path / "m")
    (tmp_path / "m.json").write_text(json.dumps(info))
    (tmp_path / "m.safetensors").write_bytes(b"garbage" * 10)
    with pytest.raises(ValueError, match="unreadable"):
        ckpt.load_cvae(tmp_path / "m")
    with pytest.raises(ValueError, match="no such"):
        ckpt.load_params(tmp_path / "absent", lambda k: init_params(TINY, k))
