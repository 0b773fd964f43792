"""The shipped checkpoints load, match their configs, and produce sane plans and contacts."""

import json
import shutil

import jax
import numpy as np
import pytest

from mfjax.control import contact as contact_sel
from mfjax.control import episode
from mfjax.garments import sample_garments
from mfjax.models import trajectory_cvae


@pytest.fixture(scope="module")
def planner():
    return episode.load_planner()


@pytest.fixture(scope="module")
def cloud(planner):
    g = sample_garments(4, "short-sleeve", 1, resolution=1000)[0]
    ids = episode.observation_ids(g.num_vertices, planner.cvae_config.num_points, 0)
    return g, g.vertices[ids]


def test_shipped_models_fit_the_limits(planner):
    for stem in ("cvae", "contact"):
        st = episode.CHECKPOINT_DIR / f"{stem}.safetensors"
        assert st.stat().st_size <= 16 * 2**20, st
    assert planner.cvae_config.text_dim == 384  # MiniLM


def test_plan_is_finite_and_starts_at_the_observation(planner, cloud):
    g, pts = cloud
    emb = np.zeros(planner.cvae_config.text_dim, np.float32)
    emb[0] = 1.0
    traj = jax.jit(trajectory_cvae.sample_trajectory, static_argnums=1)(
        planner.cvae_params, planner.cvae_config, pts, emb, jax.random.PRNGKey(0))
    traj = np.asarray(traj)
    assert traj.shape == (planner.cvae_config.num_frames, len(pts), 3)
    assert np.all(np.isfinite(traj))
    np.testing.assert_allclose(traj[0], pts, atol=1e-5)
    # A plan moves the garment by garment-sized amounts, not kilometres.
    assert np.max(np.abs(traj - pts[None])) < 2.0


def test_contacts_are_points_of_the_cloud(planner, cloud):
    g, pts = cloud
    # Desired motion: fold the lower half up (a bottom-up sub-goal).
    target = pts.copy()
    lo = pts[:, 1] < np.median(pts[:, 1])
    target[lo, 1] += 0.2
    target[lo, 2] += 0.1
    c = jax.jit(contact_sel.select_contacts, static_argnums=(1, 5, 7))(
        planner.contact_params, planner.contact_config, pts, target, jax.random.PRNGKey(1), 2,
        np.ones(len(pts), bool), 32)
    valid = np.asarray(c.valid)
    assert valid.any()
    idx = np.asarray(c.vertex_index)[valid]
    np.testing.assert_allclose(np.asarray(c.position)[valid], pts[idx], atol=1e-5)
    d = np.asarray(c.direction)[valid]
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-3)


def test_a_damaged_checkpoint_is_refused(tmp_path):
    for name in ("cvae.json", "cvae.safetensors"):
        shutil.copy(episode.CHECKPOINT_DIR / name, tmp_path / name)
    info = json.loads((tmp_path / "cvae.json").read_text())
    info["config"]["d_model"] = info["config"]["d_model"] * 2
    (tmp_path / "cvae.json").write_text(json.dumps(info))
    with pytest.raises(ValueError):
        episode.load_planner(tmp_path / "cvae", episode.CHECKPOINT_DIR / "contact")
    with pytest.raises(ValueError, match="no model checkpoint"):
        episode.load_planner(tmp_path / "missing", episode.CHECKPOINT_DIR / "contact")
