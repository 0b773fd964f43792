"""PointNet++ pieces against brute-force NumPy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.models import pointnet2 as pn


def numpy_fps(points, num_samples, first, mask=None):
    """Textbook FPS: all pairwise distances, greedy max-min."""
    n = len(points)
    valid = np.ones(n, bool) if mask is None else mask
    d = ((points[:, None] - points[None]) ** 2).sum(-1)
    chosen = [first]
    for _ in range(num_samples - 1):
        mind = d[chosen].min(0)
        mind[~valid] = -1
        chosen.append(int(np.argmax(mind)))
    return np.array(chosen)


def numpy_ball_query(points, centers, radius, k, mask=None):
    n = len(points)
    valid = np.ones(n, bool) if mask is None else mask
    out = np.zeros((len(centers), k), np.int64)
    for s, c in enumerate(centers):
        d2 = ((points - c) ** 2).sum(-1)
        inside = [i for i in range(n) if valid[i] and d2[i] < radius * radius]
        if not inside:
            inside = [int(np.argmin(np.where(valid, d2, np.inf)))]
        inside = inside[:k]
        out[s] = inside + [inside[0]] * (k - len(inside))
    return out


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    return rng.uniform(-1, 1, (300, 3)).astype(np.float32)


def test_fps_matches_numpy(cloud):
    fps = jax.jit(pn.farthest_point_sample, static_argnums=1)
    for seed in range(3):
        idx = np.asarray(fps(cloud, 64, jax.random.key(seed)))
        ref = numpy_fps(cloud.astype(np.float64), 64, int(idx[0]))
        np.testing.assert_array_equal(idx, ref)
        assert len(set(idx.tolist())) == 64
    idx0 = np.asarray(pn.farthest_point_sample(cloud, 32, None))
    np.testing.assert_array_equal(idx0, numpy_fps(cloud.astype(np.float64), 32, 0))


def test_fps_key_controls_start(cloud):
    starts = {int(pn.farthest_point_sample(cloud, 4, jax.random.key(s))[0]) for s in range(10)}
    assert len(starts) > 5
    a = pn.farthest_point_sample(cloud, 16, jax.random.key(7))
    b = pn.farthest_point_sample(cloud, 16, jax.random.key(7))
    np.testing.assert_array_equal(a, b)


def test_fps_mask_and_padding(cloud):
    mask = np.zeros(len(cloud), bool)
    mask[::3] = True
    idx = np.asarray(pn.farthest_point_sample(cloud, 40, jax.random.key(1), jnp.asarray(mask)))
    assert mask[idx].all()
    ref = numpy_fps(cloud.astype(np.float64), 40, int(idx[0]), mask)
    np.testing.assert_array_equal(idx, ref)
    # Trailing padding does not change the samples (same key, same rank of the start).
    padded = np.concatenate([cloud, np.full((50, 3), 9.0, np.float32)])
    pmask = np.concatenate([np.ones(len(cloud), bool), np.zeros(50, bool)])
    a = pn.farthest_point_sample(cloud, 30, jax.random.key(3))
    b = pn.farthest_point_sample(padded, 30, jax.random.key(3), jnp.asarray(pmask))
    np.testing.assert_array_equal(a, b)
    # More samples than valid points: all valid points first, then repeats of valid ones.
    few = np.zeros(len(cloud), bool)
    few[:5] = True
    idx = np.asarray(pn.farthest_point_sample(cloud, 8, jax.random.key(0), jnp.asarray(few)))
    assert set(idx[:5].tolist()) == set(range(5)) and few[idx].all()


def test_fps_vmaps(cloud):
    clouds = np.stack([cloud, cloud[::-1].copy(), cloud * 2])
    keys = jax.random.split(jax.random.key(0), 3)
    batched = jax.vmap(lambda p, k: pn.farthest_point_sample(p, 20, k))(clouds, keys)
    for b in range(3):
        np.testing.assert_array_equal(batched[b], pn.farthest_point_sample(clouds[b], 20, keys[b]))


@pytest.mark.parametrize("radius,k", [(0.3, 8), (0.6, 32), (0.05, 4)])
def test_ball_query_matches_numpy(cloud, radius, k):
    centers = cloud[:40] + 0.01
    idx = np.asarray(jax.jit(pn.ball_query, static_argnums=(2, 3))(cloud, centers, radius, k))
    np.testing.assert_array_equal(idx, numpy_ball_query(cloud, centers, radius, k))


def test_ball_query_mask_and_empty(cloud):
    mask = np.random.default_rng(1).random(len(cloud)) < 0.5
    centers = np.concatenate([cloud[:20], np.full((2, 3), 5.0, np.float32)])  # 2 empty balls
    idx = np.asarray(pn.ball_query(cloud, centers, 0.4, 16, jnp.asarray(mask)))
    np.testing.assert_array_equal(idx, numpy_ball_query(cloud, centers, 0.4, 16, mask))
    assert mask[idx].all()
    # k larger than N still gives k columns.
    assert pn.ball_query(cloud[:5], cloud[:2], 10.0, 8).shape == (2, 8)


def test_three_nn_interpolate_matches_numpy(cloud):
    known, feats = cloud[:50], np.random.default_rng(2).normal(size=(50, 4)).astype(np.float32)
    out = np.asarray(pn.three_nn_interpolate(cloud, known, feats))
    d2 = ((cloud[:, None] - known[None]) ** 2).sum(-1)
    nn3 = np.argsort(d2, axis=1)[:, :3]
    w = 1 / (np.take_along_axis(d2, nn3, 1) + 1e-8)
    w /= w.sum(1, keepdims=True)
    ref = (w[..., None] * feats[nn3]).sum(1)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    # Known points reproduce their own features.
    np.testing.assert_allclose(out[:50], feats, atol=1e-3)


SMALL = dict(
    sa_levels=(pn.SALevel(64, 0.3, 8, (16, 32)), pn.SALevel(16, 0.6, 8, (32, 32))),
    global_mlp=(32, 48), fp_mlps=((32,), (32,), (24,)))


@pytest.fixture(scope="module")
def encoder_and_params(cloud):
    enc = pn.PointNet2Encoder(**SMALL)
    params = jax.jit(enc.init)(jax.random.key(0), cloud, None, jax.random.key(1))
    return enc, params, jax.jit(enc.apply)


def test_encoder_shapes_and_determinism(cloud, encoder_and_params):
    enc, params, apply = encoder_and_params
    out = apply(params, cloud, None, jax.random.key(5))
    assert out["point_features"].shape == (300, 24)
    assert out["global_feature"].shape == (48,)
    assert out["level0_xyz"].shape == (64, 3) and out["level0_features"].shape == (64, 32)
    assert out["level1_idx"].shape == (16,)
    np.testing.assert_allclose(out["level0_xyz"], cloud[np.asarray(out["level0_idx"])])
    again = apply(params, cloud, None, jax.random.key(5))
    np.testing.assert_array_equal(out["point_features"], again["point_features"])
    assert np.isfinite(np.asarray(out["point_features"])).all()
    # vmap over clouds and keys.
    clouds = jnp.stack([cloud, cloud * 0.5])
    keys = jax.random.split(jax.random.key(0), 2)
    bout = jax.jit(jax.vmap(enc.apply, in_axes=(None, 0, None, 0)))(params, clouds, None, keys)
    assert bout["point_features"].shape == (2, 300, 24)
    single = apply(params, clouds[1], None, keys[1])
    np.testing.assert_allclose(bout["point_features"][1], single["point_features"], atol=1e-5)


def test_encoder_padding_invariance(cloud, encoder_and_params):
    enc, params, apply = encoder_and_params
    padded = np.concatenate([cloud, np.full((40, 3), 3.0, np.float32)])
    mask = np.concatenate([np.ones(300, bool), np.zeros(40, bool)])
    a = apply(params, cloud, None, jax.random.key(2))
    b = apply(params, padded, jnp.asarray(mask), jax.random.key(2))
    np.testing.assert_allclose(b["point_features"][:300], a["point_features"], atol=1e-5)
    np.testing.assert_allclose(b["global_feature"], a["global_feature"], atol=1e-5)


def test_encoder_gradients_finite(cloud, encoder_and_params):
    enc, params, _ = encoder_and_params

    def loss(p):
        return jnp.sum(enc.apply(p, cloud, None, jax.random.key(0))["point_features"] ** 2)

    g = jax.jit(jax.grad(loss))(params)
    leaves = jax.tree.leaves(g)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert sum(float(jnp.abs(x).sum()) for x in leaves) > 0


def test_bad_shapes_raise(cloud):
    with pytest.raises(ValueError, match="shape"):
        pn.farthest_point_sample(cloud[:, :2], 4)
    with pytest.raises(ValueError, match="centers"):
        pn.ball_query(cloud, cloud[:, :2], 0.1, 4)
    with pytest.raises(ValueError, match="fp_mlps"):
        pn.PointNet2Encoder(sa_levels=SMALL["sa_levels"], fp_mlps=((8,),)).init(
            jax.random.key(0), cloud, None, jax.random.key(0))
