"""The contact CVAE: ensemble vs separate calls, targets, checkpoints, training resume."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.control import contact as ct
from mfjax.dataset import synthetic_records
from mfjax.models import contact_cvae as cc
from mfjax.training import contact as tr

N = 256


@pytest.fixture(scope="module")
def setup():
    cfg = cc.tiny_config(N)
    params = jax.jit(cc.init_params, static_argnums=(0, 2))(cfg, jax.random.key(0), N)
    rec = synthetic_records(1, seed=3, num_points=N)[0]
    return cfg, params, rec


def test_ensemble_equals_separate_calls(setup):
    """One vmapped call over 160 keys == 160 calls that each recompute everything."""
    cfg, params, rec = setup
    p, q = rec["trajectory"][0], rec["trajectory"][10]
    keys = jax.random.split(jax.random.key(42), 160)
    inputs = jax.jit(lambda a, b: cc.prepare_inputs(a, b, cfg))(p, q)
    heat, d = jax.jit(lambda pr, i, k: cc.ensemble(pr, cfg, i, k))(params, inputs, keys)
    one = jax.jit(lambda pr, i, k: cc.sample_one(pr, cfg, i, k))
    ref = [one(params, inputs, k) for k in keys]
    ref_heat = np.stack([np.asarray(r[0]) for r in ref])
    ref_dir = np.stack([np.asarray(r[1]) for r in ref])
    assert heat.shape == (160, N) and d.shape == (160, N, 3)
    # Unchunked (one vmap over all 160 latents, the accelerator path) agrees too.
    cfg_one = dataclasses.replace(cfg, ensemble_chunk=160)
    heat1, d1 = jax.jit(lambda pr, i, k: cc.ensemble(pr, cfg_one, i, k))(params, inputs, keys)
    np.testing.assert_allclose(np.asarray(heat1), np.asarray(heat), atol=2e-6)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d), atol=2e-5)
    np.testing.assert_allclose(np.asarray(heat), ref_heat, atol=2e-6)
    np.testing.assert_allclose(np.asarray(d), ref_dir, atol=2e-5)
    # The samples differ (the latent matters) ...
    assert np.std(ref_heat, axis=0).max() > 1e-4
    # ... and the selection on either is the same.
    sel = jax.jit(ct.select_from_predictions, static_argnames=("num_grippers", "config"))
    mask = jnp.ones(N, bool)
    a = sel(p, heat, d, mask, 2, ct.SelectionConfig(nms_min_neighbors=2))
    b = sel(p, ref_heat, ref_dir, mask, 2, ct.SelectionConfig(nms_min_neighbors=2))
    np.testing.assert_array_equal(np.asarray(a.vertex_index), np.asarray(b.vertex_index))
    np.testing.assert_array_equal(np.asarray(a.confidence), np.asarray(b.confidence))


@pytest.mark.parametrize("hidden2, ng", [(32, 2), (0, 1)])
def test_select_contacts_equals_full_ensemble(setup, hidden2, ng):
    """select_contacts decodes directions only at the NMS peaks: the same contacts as the
    selection on the full [S, N] heat and [S, N, 3] direction maps of `ensemble`."""
    cfg, params, rec = setup
    if hidden2 == 0:
        cfg = dataclasses.replace(cfg, decoder_hidden2=0)
        params = jax.jit(cc.init_params, static_argnums=(0, 2))(cfg, jax.random.key(5), N)
    sel = ct.SelectionConfig(nms_min_neighbors=2)
    traj = rec["trajectory"]
    mask = jnp.asarray(ct.lower_half_mask(jnp.asarray(traj[0])))

    def full(p, t, m, k, ng):
        inputs = cc.prepare_inputs(p, t, cfg)
        heat, d = cc.ensemble(params, cfg, inputs, jax.random.split(k, 48))
        return ct.select_from_predictions(p, heat, d, m, ng, sel), heat

    def fast(p, t, m, k, ng):
        inputs = cc.prepare_inputs(p, t, cfg)
        heat = cc.ensemble_heat(params, cfg, inputs, jax.random.split(k, 48))[0]
        return ct.select_contacts(params, cfg, p, t, k, ng, m, 48, sel), heat

    a, b, m = (0, 10, mask) if ng == 2 else (5, 15, jnp.ones(N, bool))
    key = jax.random.key(7 + ng)
    (c_full, h_full) = jax.jit(full, static_argnums=4)(traj[a], traj[b], m, key, ng)
    (c_fast, h_fast) = jax.jit(fast, static_argnums=4)(traj[a], traj[b], m, key, ng)
    np.testing.assert_allclose(np.asarray(h_fast), np.asarray(h_full), atol=2e-6)
    np.testing.assert_array_equal(np.asarray(c_fast.vertex_index), np.asarray(c_full.vertex_index))
    np.testing.assert_array_equal(np.asarray(c_fast.confidence), np.asarray(c_full.confidence))
    np.testing.assert_array_equal(np.asarray(c_fast.valid), np.asarray(c_full.valid))
    assert np.asarray(c_fast.valid)[0]
    np.testing.assert_allclose(np.asarray(c_fast.direction), np.asarray(c_full.direction),
                               atol=2e-5)
    np.testing.assert_allclose(np.asarray(c_fast.group_mean), np.asarray(c_full.group_mean),
                               atol=1e-6)


def test_select_contacts_jit_end_to_end(setup):
    cfg, params, rec = setup
    f = jax.jit(ct.select_contacts,
                static_argnames=("config", "num_grippers", "num_samples", "selection"))
    traj = rec["trajectory"]
    mask = ct.lower_half_mask(jnp.asarray(traj[0]))
    kw = dict(num_grippers=2, num_samples=32, selection=ct.SelectionConfig(nms_min_neighbors=2))
    c1 = f(params, cfg, traj[0], traj[10], jax.random.key(1), region_mask=mask, **kw)
    # (jit caches are shared by every wrapper of the same function and options, so other
    # test modules' calls may already be in it: count the growth.)
    compiled = f._cache_size()
    c2 = f(params, cfg, traj[5], traj[15], jax.random.key(2), region_mask=mask, **kw)
    assert f._cache_size() == compiled  # a second cloud does not recompile
    for c in (c1, c2):
        assert c.position.shape == (2, 3) and c.direction.shape == (2, 3)
        assert c.vertex_index.dtype == jnp.int32 and c.valid.dtype == jnp.bool_
        v = np.asarray(c.valid)
        assert v[0]
        assert np.asarray(mask)[np.asarray(c.vertex_index)[v]].all()
    # Same key, same answer (MetaFold's fixed seed).
    c3 = f(params, cfg, traj[0], traj[10], jax.random.key(1), region_mask=mask, **kw)
    np.testing.assert_array_equal(np.asarray(c1.vertex_index), np.asarray(c3.vertex_index))


def test_targets_match_numpy(setup):
    cfg, _, _ = setup
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.3, 0.3, (200, 3)).astype(np.float32)
    g = pts[[10, 20]]
    motion = np.array([[0.0, 0.3, 0.1], [0.1, 0.0, 0.0]], np.float32)
    for active in ([True, True], [False, True]):
        act = np.array(active)
        heat, d = cc.make_targets(jnp.asarray(pts), jnp.asarray(g), jnp.asarray(motion),
                                  jnp.asarray(act), cfg)
        c = pts.mean(0)
        s = np.sqrt(((pts - c) ** 2).sum(1).max())
        dist = np.linalg.norm((pts[:, None] - g[None]) / s, axis=-1)
        dist[:, ~act] = np.inf
        want = np.exp(-dist ** 2 / (2 * cfg.heat_sigma ** 2)).max(1)
        np.testing.assert_allclose(np.asarray(heat), want, atol=1e-6)
        unit = motion / np.linalg.norm(motion, axis=1, keepdims=True)
        np.testing.assert_allclose(np.asarray(d), unit[np.argmin(dist, 1)], atol=1e-6)
        assert float(heat[10 if active[0] else 20]) == pytest.approx(1.0)


def test_prepare_inputs(setup):
    cfg, _, rec = setup
    p, q = rec["trajectory"][0], rec["trajectory"][10]
    inp = cc.prepare_inputs(jnp.asarray(p), jnp.asarray(q), cfg)
    assert inp.features.shape == (N, cc.NUM_INPUT_FEATURES)
    f = np.asarray(inp.features)
    scale = float(inp.scale)
    np.testing.assert_allclose(f[:, :3] * scale + np.asarray(inp.centre), p, atol=1e-5)
    np.testing.assert_allclose(f[:, 6:9] * scale, q - p, atol=1e-5)
    np.testing.assert_allclose(f[:, 5], 1.0, atol=1e-3)  # flat sheet: normals straight up
    np.testing.assert_allclose(f[:, 10], scale, rtol=1e-6)
    np.testing.assert_allclose(f[:, 11:14], 0.0, atol=1e-6)  # ManiFM's cloth values
    np.testing.assert_allclose(f[:, 14:17], 1.0)
    with pytest.raises(ValueError, match="target_points"):
        cc.prepare_inputs(jnp.zeros((10, 3)), jnp.zeros((11, 3)), cfg)


def test_save_load_roundtrip(setup, tmp_path):
    cfg, params, _ = setup
    cc.save_contact(tmp_path / "m", params, cfg)
    loaded, cfg2 = cc.load_contact(tmp_path / "m")
    assert cfg2 == cfg
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), b)
    # A file whose config does not match its parameters is refused with the reason.
    info = json.loads((tmp_path / "m.json").read_text())
    info["config"]["decoder_hidden"] = 48
    (tmp_path / "m.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="does not match"):
        cc.load_contact(tmp_path / "m")
    with pytest.raises(ValueError, match="unknown fields"):
        cc.ContactConfig.from_dict({"nope": 1})


def test_sample_segment_start0_prob(setup):
    """start0_prob = 1: every segment starts at frame 0; 0.5: about half of them."""
    _, _, rec = setup
    traj, paths = jnp.asarray(rec["trajectory"]), jnp.asarray(rec["grasp_paths"])
    act = jnp.asarray(rec["grasp_active"])
    keys = jax.random.split(jax.random.key(0), 200)

    def starts(p0):
        tc = tr.ContactTrainConfig(start0_prob=p0, rotation_deg=0.0, height_scale=(1.0, 1.0))
        seg = jax.jit(jax.vmap(lambda k: tr.sample_segment(traj, paths, act, k, tc)))(keys)
        at0 = np.all(np.asarray(seg["points"]) == np.asarray(traj[0])[None], axis=(1, 2))
        return at0.mean()

    assert starts(1.0) == 1.0
    assert 0.35 < starts(0.5) < 0.65
    assert starts(0.0) < 0.2
    with pytest.raises(ValueError, match="start0_prob"):
        tr.ContactTrainConfig(start0_prob=1.5)


def test_score_contacts_matching():
    grasp = np.array([[[0.0, 0, 0], [1.0, 0, 0]]])
    motion = np.array([[[0.0, 1, 0], [0.0, 1, 0]]])
    pos = np.array([[[1.01, 0, 0], [0.0, 0.02, 0]]])  # slots swapped, both near
    dirs = np.array([[[0.0, 1, 0], [1.0, 0, 0]]])
    sc = tr.score_contacts(pos, dirs, np.array([[True, True]]), grasp, motion,
                           np.array([[True, True]]), 0.03, 0.9)
    np.testing.assert_allclose(sc["dist"], [[0.02, 0.01]], atol=1e-9)
    np.testing.assert_array_equal(sc["aligned"], [[False, True]])
    # One active gripper: the nearer contact counts.
    sc = tr.score_contacts(pos, dirs, np.array([[True, False]]), grasp, motion,
                           np.array([[False, True]]), 0.03, 0.9)
    assert sc["hit"][0, 1] and sc["cos"][0, 1] == pytest.approx(1.0)


def test_train_resume_equals_uninterrupted(tmp_path):
    cfg = cc.tiny_config(128, sa_levels=cc.tiny_config(128).sa_levels)
    recs = tr.records_from_list(synthetic_records(8, seed=0, num_points=128))
    tc = tr.ContactTrainConfig(steps=4, batch_size=4, save_every=2, log_every=1,
                               warmup_steps=1)
    full = tr.train(None, tmp_path / "a", cfg, tc, records=recs, progress=False)
    tc2 = tr.ContactTrainConfig(**{**tc.to_dict(), "height_scale": tc.height_scale,
                                   "steps": 4})
    # Stop after 2 steps (as if killed), then resume to 4.
    class Stop(Exception):
        pass

    def stop_at_2(step, _):
        if step == 2:
            raise Stop

    with pytest.raises(Stop):
        tr.train(None, tmp_path / "b", cfg, tc2, records=recs, progress=False,
                 on_step=stop_at_2)
    resumed = tr.train(None, tmp_path / "b", cfg, tc2, records=recs, progress=False)
    assert int(resumed.step) == 4
    for a, b in zip(jax.tree_util.tree_leaves(full.params),
                    jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    lines = [json.loads(l) for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines if "loss" in l] == [1, 2, 3, 4]
    assert (tmp_path / "b" / "contact.safetensors").is_file()
    with pytest.raises(ValueError, match="different configuration"):
        tr.train(None, tmp_path / "b", cfg, tr.ContactTrainConfig(steps=4, batch_size=4, lr=1.0),
                 records=recs, progress=False)


def test_init_from_a_saved_contact_model_fine_tunes_it(tmp_path):
    """init_from starts a fresh run from a saved model: after one step it is one optimiser
    step (<= lr per parameter, Adam) from the saved parameters, far nearer than the random
    init; a resume needs no init_from and keeps it in config.json; another config is
    refused by name."""
    cfg = cc.tiny_config(128, sa_levels=cc.tiny_config(128).sa_levels)
    recs = tr.records_from_list(synthetic_records(8, seed=0, num_points=128))
    tc = tr.ContactTrainConfig(steps=6, batch_size=4, save_every=100, log_every=1,
                               warmup_steps=1, lr=1e-3)
    base = tr.train(None, tmp_path / "base", cfg, tc, records=recs, progress=False)
    saved = jax.device_get(base.params)
    gap = lambda a, b: max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                           for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    ft = tr.train(None, tmp_path / "ft", cfg, tc, records=recs, progress=False,
                  time_limit_s=0.0, init_from=tmp_path / "base" / "contact")
    assert int(ft.step) == 1
    assert gap(ft.params, saved) <= 1.5 * tc.lr
    fresh = cc.init_params(cfg, jax.random.key(tc.seed + 1), 128)
    assert gap(fresh, saved) > 3 * tc.lr
    again = tr.train(None, tmp_path / "ft", cfg, tc, records=recs, progress=False,
                     time_limit_s=0.0)
    assert int(again.step) == 2
    config = json.loads((tmp_path / "ft" / "config.json").read_text())
    assert config["init_from"] == str(tmp_path / "base" / "contact")
    other = dataclasses.replace(cfg, latent_dim=cfg.latent_dim + 1)
    with pytest.raises(ValueError, match="init_from .* architecture differs"):
        tr.train(None, tmp_path / "bad", other, tc, records=recs, progress=False,
                 time_limit_s=0.0, init_from=tmp_path / "base" / "contact")
    # The loss's settings (targets, weights) may change: same parameters, new loss.
    sharper = dataclasses.replace(cfg, heat_sigma=cfg.heat_sigma / 2, kl_weight=0.02)
    ft2 = tr.train(None, tmp_path / "ft2", sharper, tc, records=recs, progress=False,
                   time_limit_s=0.0, init_from=tmp_path / "base" / "contact")
    assert int(ft2.step) == 1 and gap(ft2.params, saved) <= 1.5 * tc.lr
    assert cc.contact_config(tmp_path / "ft2" / "contact").heat_sigma == sharper.heat_sigma


def test_benchmark_ensemble_reports(setup):
    cfg, params, _ = setup
    r = ct.benchmark_ensemble(num_samples=8, num_points=N, repeats=2, params=params, config=cfg)
    assert r["what"] == "ensemble" and r["num_samples"] == 8 and r["num_points"] == N
    assert 0 < r["ms_min"] <= r["ms"] and 0 < r["network_ms"] and r["cpu_ms"] > 0
    json.dumps(r)


def test_select_contacts_motion_gate(setup):
    """With `min_motion_fraction` the contacts are points the target moves at least that
    fraction of the most; the gate equals passing the same mask as the region."""
    cfg, params, rec = setup
    traj = rec["trajectory"]
    p, t = jnp.asarray(traj[0]), jnp.asarray(traj[10])
    mag = np.linalg.norm(np.asarray(t - p), axis=1)
    f = jax.jit(ct.select_contacts,
                static_argnames=("config", "num_grippers", "num_samples", "selection"))
    everywhere = jnp.ones(N, bool)
    gated = f(params, cfg, p, t, jax.random.key(3), num_grippers=2, region_mask=everywhere,
              num_samples=32, selection=ct.SelectionConfig(nms_min_neighbors=2,
                                                           min_motion_fraction=0.5))
    moving = jnp.asarray(mag >= 0.5 * mag.max())
    masked = f(params, cfg, p, t, jax.random.key(3), num_grippers=2, region_mask=moving,
               num_samples=32, selection=ct.SelectionConfig(nms_min_neighbors=2))
    np.testing.assert_array_equal(np.asarray(gated.vertex_index), np.asarray(masked.vertex_index))
    v = np.asarray(gated.valid)
    assert v[0]
    assert (mag[np.asarray(gated.vertex_index)[v]] >= 0.5 * mag.max()).all()


def test_select_contacts_primary_motion_equals_full_ensemble(setup):
    """The two-pass selection of `select_contacts` (directions decoded at the peaks only)
    equals `select_moving` over `select_from_predictions` on the full ensemble maps."""
    cfg, params, rec = setup
    traj = rec["trajectory"]
    p, t = jnp.asarray(traj[0]), jnp.asarray(traj[10])
    sel = ct.SelectionConfig(nms_min_neighbors=2, primary_min_motion=0.6)
    region = jnp.ones(N, bool)
    key = jax.random.key(4)

    def full(p, t):
        heat, d = cc.ensemble(params, cfg, cc.prepare_inputs(p, t, cfg), jax.random.split(key, 48))
        motion = ct.motion_fraction(p, t, region)
        pick = lambda m, ng: ct.select_from_predictions(p, heat, d, m, ng, sel)  # noqa: E731
        return ct.select_moving(pick, p, motion, region, 2, sel)

    fast = jax.jit(lambda p, t: ct.select_contacts(params, cfg, p, t, key, 2, region, 48, sel))
    a, b = fast(p, t), jax.jit(full)(p, t)
    np.testing.assert_array_equal(np.asarray(a.vertex_index), np.asarray(b.vertex_index))
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_allclose(np.asarray(a.direction), np.asarray(b.direction), atol=2e-5)
