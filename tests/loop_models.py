"""Small random-weight planners shared by the closed-loop tests (not a test module)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.control.closed_loop import LoopConfig, Planner
from mfjax.models import contact_cvae as cc
from mfjax.models import trajectory_cvae as tc
from mfjax.models.pointnet2 import SALevel

N = 128
# The closed-loop tests' loop: two plans of 3 frames, 2 simulator steps a frame, 8 samples,
# one grasp round (test_closed_loop's regrasp test and the arm tests run two).
LOOP = LoopConfig(replan_frames=3, max_replans=2, settle_frames=1, steps_per_frame=2,
                  num_samples=8, regrasps=0)
CVAE = tc.CVAEConfig(num_points=N, text_dim=8, lang_dim=16, latent_dim=8, d_model=32,
                     num_heads=2, enc_layers=1, dec_layers=1, num_tokens=32,
                     sa_levels=(SALevel(32, 0.3, 8, (16, 32)), SALevel(8, 0.6, 8, (32, 32))),
                     global_mlp=(32, 64), fp_mlps=((64, 32), (32, 32), (32, 32)), head_mlp=(32,))
CONTACT = cc.tiny_config(N)


def moving_planner(advance: float, lift: float, rise: float = 0.0) -> Planner:
    """Random-weight models whose plan moves every point along one smooth path.

    The CVAE's output layer starts at zero (no planned motion, so no contact and no
    grasp); its bias alone makes every point advance `advance` in y and rise up to `lift`
    on the way (normalised units), so selection and grippers have a motion to act on;
    `rise` more in z at the end (the plan then ends above where it began).
    """
    cvae = tc.init_params(CVAE, jax.random.PRNGKey(0))
    f = np.arange(1, CVAE.num_frames, dtype=np.float32)[:, None] / (CVAE.num_frames - 1)
    path = np.concatenate([0 * f, advance * f, lift * np.sin(np.pi * f) + rise * f], axis=1)
    cvae["params"]["head_out"]["bias"] = jnp.asarray(path.reshape(-1))
    return Planner(cvae, cc.init_params(CONTACT, jax.random.PRNGKey(1), N), CVAE, CONTACT)


def moving_path(cloud, u, advance: float = 0.2, lift: float = 0.1, rise: float = 0.0):
    """Metres [..., 3]: how far `moving_planner(advance, lift, rise)`'s plan from `cloud`
    [N, 3] has moved every point at progress u (frame 20 u): its normalised path times
    the cloud's radius about its mean."""
    scale = np.max(np.linalg.norm(cloud - cloud.mean(0), axis=-1))
    u = np.asarray(u, np.float64)[..., None]
    return scale * np.concatenate([0 * u, advance * u, lift * np.sin(np.pi * u) + rise * u], -1)


def two_tshirts():
    """Two small T-shirts (about 300 vertices each) for compile-light loops."""
    from mfjax.garments import sample_garments
    return sample_garments(2, "short-sleeve", 2, resolution=300)


def bottom_up_stage():
    """One two-gripper stage with a random 8-d text embedding (the tiny CVAE's text_dim)."""
    from mfjax.control import episode
    rng = np.random.default_rng(0)
    return episode.StagePlan(["short-sleeve/bottom-up"],
                             rng.normal(size=(1, 8)).astype(np.float32), (2,), [1.0])


# Module fixtures for the closed-loop test files (imported there; one instance per module).
@pytest.fixture(scope="module")
def planner():
    return moving_planner(advance=0.2, lift=0.1)


@pytest.fixture(scope="module")
def garments():
    return two_tshirts()


@pytest.fixture(scope="module")
def stages():
    # One two-gripper stage keeps compile time small.
    return bottom_up_stage()
