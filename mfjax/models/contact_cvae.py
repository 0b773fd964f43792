"""The contact-synthesis CVAE (ManiFoundation style) and its one-condition ensemble.

Given the current cloud P and a planned cloud P' (same point order), predict per point a
contact heatmap (where to grasp) and a unit motion direction (which way to pull).

Per-point input, in the frame of `geometry.normalize_cloud(P)` (centroid 0, max radius 1):
normalised xyz, upward-oriented PCA normal, the desired motion (P' - P) / scale and its
length, the cloud scale (metres), and the cloth's physical properties (friction,
log-stretch, log-bend relative to ManiFM's cloth values 0.5 / 500 / 0.01) with their masks
(1 = known). A PointNet++ (the blocks of `mfjax.models.pointnet2`, with these input
features at the finest level) gives per-point features f_n [N, 128]. The latent z [64] is
one vector per sample, broadcast to the points.

Decoder, separable for the ensemble: its first layer W [f_n; z_s] + b is written as
A f_n + B z_s + b, so A f_n is computed once per cloud, B z_s once per sample, and only
the cheap rest (GELU, one hidden layer, the 4 outputs) runs per (sample, point). The
encoder (training only) pools per-point [f_n, heat target, heat * direction target] into
the posterior mean and log-variance.

Training targets (`make_targets`): Euclidean Gaussian heatmaps around the oracle's gripper
positions at the segment's start (Euclidean, not geodesic: the simulator grasps every
free vertex within a radius, both layers alike, so Euclidean is what a grasp does);
direction map = the normalised motion of the nearest active gripper over the segment.
Loss: heat_weight * heatmap MSE (weighted 1 + heat_pos_weight * target, since the peaks
cover a few % of the points) + direction_weight * heat-weighted (1 - cos) + beta * KL,
beta annealed linearly from 0 over `kl_anneal_steps`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax import geometry
from mfjax.models import pointnet2 as pn2

# ManiFM's cloth properties: friction, stretch stiffness, bend stiffness.
CLOTH_PHYSICS = (0.5, 500.0, 0.01)
NUM_INPUT_FEATURES = 17  # xyz 3, normal 3, motion 3, |motion| 1, scale 1, physics 3, masks 3
# ContactConfig fields that set only the training targets and loss, not the parameters
# (a fine-tune may change them).
LOSS_FIELDS = ("heat_sigma", "heat_weight", "heat_pos_weight", "direction_weight",
               "kl_weight", "kl_anneal_steps")


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """Static model and loss settings (hashable; saved as JSON beside checkpoints)."""

    latent_dim: int = 64
    feature_dim: int = 128
    sa_levels: tuple[pn2.SALevel, ...] = (
        pn2.SALevel(512, 0.2, 32, (32, 32, 64)),
        pn2.SALevel(128, 0.4, 32, (64, 64, 128)),
    )
    global_mlp: tuple[int, ...] = (128, 256)
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 128), (128, 128), (128, 128))
    encoder_mlp: tuple[int, ...] = (128, 128)
    decoder_hidden: int = 128     # width of the separable first layer
    decoder_hidden2: int = 0      # optional per-(sample, point) hidden layer (0 = none)
    # Samples per vmapped chunk of the ensemble decoder; 0 = auto: 16 on the CPU (keeps
    # the [chunk, N, H] activations in cache), all samples at once on accelerators.
    ensemble_chunk: int = 0
    normal_k: int = 16
    heat_sigma: float = 0.08      # normalised units
    heat_weight: float = 10.0
    heat_pos_weight: float = 20.0  # MSE weight 1 + this * target: the peaks are sparse
    direction_weight: float = 1.0
    kl_weight: float = 0.01
    kl_anneal_steps: int = 1000

    def __post_init__(self):
        if self.latent_dim < 1 or self.feature_dim < 1:
            raise ValueError("ContactConfig: latent_dim and feature_dim must be >= 1")
        if self.fp_mlps[-1][-1] != self.feature_dim:
            raise ValueError(
                f"ContactConfig: fp_mlps[-1][-1] ({self.fp_mlps[-1][-1]}) must equal "
                f"feature_dim ({self.feature_dim})")
        if len(self.fp_mlps) != len(self.sa_levels) + 1:
            raise ValueError("ContactConfig: fp_mlps needs len(sa_levels) + 1 entries")
        if self.ensemble_chunk < 0:
            raise ValueError(f"ContactConfig.ensemble_chunk must be >= 0, got {self.ensemble_chunk}")
        if self.heat_sigma <= 0:
            raise ValueError(f"ContactConfig.heat_sigma must be > 0, got {self.heat_sigma}")

    def architecture(self) -> dict[str, Any]:
        """The fields that shape the parameters and the forward pass: `to_dict` less
        `LOSS_FIELDS` (two configs with equal architectures share parameters)."""
        return {k: v for k, v in self.to_dict().items() if k not in LOSS_FIELDS}

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sa_levels"] = [dataclasses.asdict(l) for l in self.sa_levels]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ContactConfig":
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ContactConfig.from_dict: unknown fields {sorted(unknown)}")
        if "sa_levels" in d:
            d["sa_levels"] = tuple(
                pn2.SALevel(int(l["num_points"]), float(l["radius"]), int(l["num_neighbors"]),
                            tuple(int(x) for x in l["mlp"])) for l in d["sa_levels"])
        for k in ("global_mlp", "encoder_mlp"):
            if k in d:
                d[k] = tuple(int(x) for x in d[k])
        if "fp_mlps" in d:
            d["fp_mlps"] = tuple(tuple(int(x) for x in m) for m in d["fp_mlps"])
        return cls(**d)


def tiny_config(num_points: int = 256, **overrides) -> ContactConfig:
    """A small model for CPU tests on clouds of `num_points` points."""
    base = dict(
        latent_dim=16, feature_dim=64,
        sa_levels=(pn2.SALevel(max(8, num_points // 4), 0.25, 16, (32, 64)),
                   pn2.SALevel(max(4, num_points // 16), 0.5, 16, (64, 64))),
        global_mlp=(64, 128), fp_mlps=((128, 64), (64, 64), (64, 64)),
        encoder_mlp=(64, 64), decoder_hidden=64, decoder_hidden2=32, normal_k=8,
        kl_anneal_steps=200)
    base.update(overrides)
    return ContactConfig(**base)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class ContactInputs:
    """Per-cloud model inputs (one cloud; vmap for batches).

    Attributes:
      features: float32 [N, 17], see the module docstring.
      xyz: float32 [N, 3], normalised P.
      centre: float32 [3], scale: float32 [] (P = xyz * scale + centre).
    """

    features: jax.Array
    xyz: jax.Array
    centre: jax.Array
    scale: jax.Array


def prepare_inputs(points: jax.Array, target_points: jax.Array, config: ContactConfig,
                   physics: tuple[float, float, float] | None = CLOTH_PHYSICS
                   ) -> ContactInputs:
    """Build the per-point model input from P and P' (world units).

    Args:
      points: float [N, 3], the current cloud P.
      target_points: float [N, 3], the planned cloud P' (same point order).
      config: `ContactConfig` (uses `normal_k`).
      physics: (friction, stretch, bend) or None for unknown (masks 0).

    Returns:
      `ContactInputs`.
    """
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"prepare_inputs: points must be [N, 3], got {points.shape}")
    if target_points.shape != points.shape:
        raise ValueError(
            f"prepare_inputs: target_points {target_points.shape} must match points {points.shape}")
    points = points.astype(jnp.float32)
    xyz, centre, scale = geometry.normalize_cloud(points)
    normals = geometry.estimate_normals(xyz, min(config.normal_k, points.shape[0]))
    motion = (target_points.astype(jnp.float32) - points) / scale
    mag = jnp.linalg.norm(motion, axis=-1, keepdims=True)
    n = points.shape[0]
    if physics is None:
        phys = jnp.zeros((3,), jnp.float32)
        mask = jnp.zeros((3,), jnp.float32)
    else:
        f, s, b = physics
        ref = CLOTH_PHYSICS
        phys = jnp.asarray([f / ref[0] - 1.0, np.log10(s / ref[1]), np.log10(b / ref[2])],
                           jnp.float32)
        mask = jnp.ones((3,), jnp.float32)
    glob = jnp.concatenate([scale[None], phys, mask])
    feats = jnp.concatenate(
        [xyz, normals, motion, mag, jnp.broadcast_to(glob, (n, glob.shape[0]))], axis=-1)
    return ContactInputs(features=feats, xyz=xyz, centre=centre, scale=scale)


class _SetAbstraction(nn.Module):
    """FPS centres + `geometry.ball_knn` grouping + shared MLP + max-pool.

    The grouping differs from `pointnet2.ball_query` (first k in index order) only in
    taking the k nearest inside the ball; it is one matmul + TopK, several times faster
    on the CPU. Call: (xyz [N,3], feats [N,C], key) -> (centres [S,3], feats [S,C']).
    """

    level: pn2.SALevel

    @nn.compact
    def __call__(self, xyz, feats, key):
        lvl = self.level
        centre_idx = pn2.farthest_point_sample(xyz, lvl.num_points, key)
        centres = xyz[centre_idx]
        nbr = geometry.ball_knn(xyz, centres, lvl.radius, min(lvl.num_neighbors, xyz.shape[0]))
        rel = (xyz[nbr] - centres[:, None, :]) / lvl.radius
        grouped = jnp.concatenate([rel, feats[nbr]], axis=-1)
        h = pn2.SharedMLP(lvl.mlp, name="mlp")(grouped)
        return centres, jnp.max(h, axis=1)


class _Backbone(nn.Module):
    """PointNet++ with input features at the finest level: (xyz [N,3], feats [N,C], key)
    -> per-point features [N, feature_dim]."""

    config: ContactConfig

    @nn.compact
    def __call__(self, xyz, feats, key):
        cfg = self.config
        keys = jax.random.split(key, len(cfg.sa_levels))
        xyzs, levels = [xyz], [feats]
        cur_xyz, cur_feat = xyz, feats
        for l, lvl in enumerate(cfg.sa_levels):
            cur_xyz, cur_feat = _SetAbstraction(lvl, name=f"sa{l}")(cur_xyz, cur_feat, keys[l])
            xyzs.append(cur_xyz)
            levels.append(cur_feat)
        glob = pn2.GlobalSetAbstraction(cfg.global_mlp, name="global_sa")(cur_xyz, cur_feat)
        top = jnp.broadcast_to(glob, (cur_xyz.shape[0], glob.shape[-1]))
        h = pn2.SharedMLP(cfg.fp_mlps[0], name="fp_global")(
            jnp.concatenate([top, cur_feat], -1))
        nl = len(cfg.sa_levels)
        for j, l in enumerate(range(nl - 1, -1, -1)):
            h = pn2.FeaturePropagation(cfg.fp_mlps[j + 1], name=f"fp{l}")(
                xyzs[l], levels[l], xyzs[l + 1], h)
        return h


class ContactCVAE(nn.Module):
    """The CVAE; its methods work on one cloud (see `ContactInputs`).

    Methods (call through `apply(..., method=...)`):
      condition(inputs, key) -> f [N, F]
      encode(f, heat [N], direction [N, 3]) -> (mu [L], logvar [L])
      point_part(f) -> A f + b  [N, H]
      latent_part(z [L]) -> B z  [H]
      head(af [N, H], bz [H]) -> (heat_logit [N], direction [N, 3] unit)
      __call__(inputs, heat, direction, key) -> training outputs dict
    """

    config: ContactConfig

    def setup(self):
        cfg = self.config
        self.backbone = _Backbone(cfg)
        self.enc_mlp = pn2.SharedMLP(cfg.encoder_mlp)
        self.enc_out = nn.Dense(2 * cfg.latent_dim)
        self.dec_a = nn.Dense(cfg.decoder_hidden, use_bias=True)
        self.dec_b = nn.Dense(cfg.decoder_hidden, use_bias=False)
        self.dec_h = nn.Dense(cfg.decoder_hidden2) if cfg.decoder_hidden2 > 0 else None
        # Heat logit bias -4 (sigmoid 0.018, about the mean target): training starts from
        # "no contact anywhere" instead of 0.5 everywhere.
        self.dec_out = nn.Dense(4, bias_init=lambda k, shape, dtype=jnp.float32:
                                jnp.zeros(shape, dtype).at[0].set(-4.0))

    def condition(self, inputs: ContactInputs, key: jax.Array) -> jax.Array:
        return self.backbone(inputs.xyz, inputs.features, key)

    def encode(self, f, heat, direction):
        x = jnp.concatenate([f, heat[:, None], heat[:, None] * direction], axis=-1)
        h = self.enc_mlp(x)
        pooled = jnp.concatenate([jnp.max(h, axis=0), jnp.mean(h, axis=0)])
        out = self.enc_out(pooled)
        mu, logvar = jnp.split(out, 2)
        return mu, jnp.clip(logvar, -10.0, 10.0)

    def point_part(self, f):
        return self.dec_a(f)

    def latent_part(self, z):
        return self.dec_b(z)

    def head(self, af, bz):
        # ReLU, not GELU: this is the one part that runs S * N times.
        h = nn.relu(af + bz[None, :])
        if self.dec_h is not None:
            h = nn.relu(self.dec_h(h))
        out = self.dec_out(h)
        return out[:, 0], geometry.safe_normalize(out[:, 1:])

    def __call__(self, inputs: ContactInputs, heat, direction, key):
        k_fps, k_z = jax.random.split(key)
        f = self.condition(inputs, k_fps)
        mu, logvar = self.encode(f, heat, direction)
        z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(k_z, mu.shape)
        logit, d = self.head(self.point_part(f), self.latent_part(z))
        return {"heat_logit": logit, "direction": d, "mu": mu, "logvar": logvar}


def init_params(config: ContactConfig, key: jax.Array, num_points: int = 2048) -> Any:
    """Initial parameters (their shapes do not depend on `num_points`, which must only be
    at least the first SA level's point count)."""
    if num_points < config.sa_levels[0].num_points:
        raise ValueError(f"init_params: num_points {num_points} < the first SA level's "
                         f"{config.sa_levels[0].num_points} centres")
    model = ContactCVAE(config)

    # One compiled call: op-by-op (eager) initialisation is tens of seconds on a CPU.
    @jax.jit
    def init(key):
        k1, k2 = jax.random.split(key)
        pts = jax.random.uniform(k1, (num_points, 3), minval=-0.3, maxval=0.3)
        inputs = prepare_inputs(pts, pts, config)
        heat = jnp.zeros((num_points,))
        direction = jnp.zeros((num_points, 3))
        return model.init(k2, inputs, heat, direction, k2)["params"]

    return init(key)


# Fixed key for the farthest-point-sampling start at inference: the condition is a
# deterministic function of the cloud.
_FPS_KEY_SEED = 0


def _decoder_parts(params: Any, config: ContactConfig, inputs: ContactInputs,
                   keys: jax.Array):
    """The two parts of the decoder's first layer, shared by the S samples: af float32
    [N, H] (A f of the condition, computed once) and bz float32 [S, H] (B z_s, z_s drawn
    with keys[s]); also the module and its variables."""
    model = ContactCVAE(config)
    v = {"params": params}
    f = model.apply(v, inputs, jax.random.PRNGKey(_FPS_KEY_SEED), method=ContactCVAE.condition)
    af = model.apply(v, f, method=ContactCVAE.point_part)
    z = jax.vmap(lambda k: jax.random.normal(k, (config.latent_dim,)))(keys)
    bz = model.apply(v, z, method=ContactCVAE.latent_part)
    return model, v, af, bz


def ensemble(params: Any, config: ContactConfig, inputs: ContactInputs, keys: jax.Array
             ) -> tuple[jax.Array, jax.Array]:
    """Predictions for S latent samples, computing the condition once.

    z_s = N(0, I) drawn with keys[s]; the PointNet++ features and A f run once, then
    only B z_s and the per-(sample, point) head are vmapped over the samples.

    Args:
      params: model parameters.
      config: `ContactConfig`.
      inputs: `ContactInputs` of one cloud.
      keys: [S] PRNG keys (one per sample).

    Returns:
      (heat float32 [S, N] in [0, 1], direction float32 [S, N, 3] unit vectors).
    """
    model, v, af, bz = _decoder_parts(params, config, inputs, keys)  # bz [S, H]
    decode = jax.vmap(lambda b: model.apply(v, af, b, method=ContactCVAE.head))
    s = bz.shape[0]
    c = _chunk_size(config, s)
    if c == s:
        logit, d = decode(bz)
    else:
        # vmap within chunks of c samples, lax.map over the chunks: the [c, N, H]
        # hidden activations stay in cache instead of one [S, N, H] buffer.
        logit, d = jax.lax.map(decode, bz.reshape(s // c, c, bz.shape[-1]))
        logit, d = logit.reshape(s, -1), d.reshape(s, -1, 3)
    return jax.nn.sigmoid(logit), d


def _chunk_size(config: ContactConfig, s: int) -> int:
    """Samples per vmapped chunk of the ensemble decoder (a divisor of s)."""
    chunk = config.ensemble_chunk or (16 if jax.default_backend() == "cpu" else s)
    c = min(chunk, s)
    if s % c:
        c = 1 if s < 2 else max(d for d in range(1, c + 1) if s % d == 0)
    return c


def _heat_logit(params: Any, config: ContactConfig, af: jax.Array, bz: jax.Array) -> jax.Array:
    """The heat column of `ContactCVAE.head` alone: float [N] from af [N, H], bz [H]."""
    h = jax.nn.relu(af + bz[None, :])
    if config.decoder_hidden2 > 0:
        dh = params["dec_h"]
        h = jax.nn.relu(h @ dh["kernel"] + dh["bias"])
    out = params["dec_out"]
    return h @ out["kernel"][:, 0] + out["bias"][0]


def ensemble_heat(params: Any, config: ContactConfig, inputs: ContactInputs, keys: jax.Array
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The heatmaps of S latent samples, without the direction maps (the selection needs
    directions only at a few peaks: `directions_at`).

    Same latents and condition as `ensemble`; per (sample, point) only the heat column
    of the output layer runs, a quarter of the output work and no [S, N, 3] buffer.

    Args:
      params, config, inputs: as `ensemble`.
      keys: [S] PRNG keys (one per sample).

    Returns:
      (heat float32 [S, N] in [0, 1] (equal to `ensemble`'s up to float rounding),
       af float32 [N, H] and bz float32 [S, H], the two parts of the decoder's first
       layer, for `directions_at`).
    """
    model, v, af, bz = _decoder_parts(params, config, inputs, keys)  # bz [S, H]
    s = bz.shape[0]
    if config.decoder_hidden2 == 0 and jax.default_backend() == "cpu":
        # logit[s, n] = b + sum_h w_h relu(af[n, h] + bz[s, h]), one h at a time into an
        # [S, N] accumulator that stays in cache: one fused pass per h instead of an
        # [S, N, H] hidden tensor and a mat-vec (measured on the 2-core CPU, S = 160,
        # N = 2048, H = 128: 4 ms instead of 29 ms; the sum runs in another order, so
        # the heat equals the other path's to float rounding).
        out = params["dec_out"]
        w, b0 = jnp.asarray(out["kernel"])[:, 0], jnp.asarray(out["bias"])[0]
        af_t, bz_t = af.T, bz.T

        def add(h, acc):
            return acc + w[h] * jax.nn.relu(af_t[h][None, :] + bz_t[h][:, None])

        logit = jax.lax.fori_loop(0, af.shape[1], add,
                                  jnp.full((s, af.shape[0]), b0, af.dtype), unroll=8)
        return jax.nn.sigmoid(logit), af, bz
    c = _chunk_size(config, s)
    decode = jax.vmap(lambda b: _heat_logit(params, config, af, b))
    if c == s:
        logit = decode(bz)
    else:
        logit = jax.lax.map(decode, bz.reshape(s // c, c, bz.shape[-1])).reshape(s, -1)
    return jax.nn.sigmoid(logit), af, bz


def directions_at(params: Any, config: ContactConfig, af: jax.Array, bz: jax.Array,
                  point_index: jax.Array) -> jax.Array:
    """Sample s's predicted unit direction at the points `point_index[s]`.

    Args:
      af: float [N, H], bz: float [S, H] (from `ensemble_heat`).
      point_index: int32 [S, G], indices into the cloud (clipped to be valid).

    Returns:
      float32 [S, G, 3], equal to `ensemble(...)[1]` gathered at `point_index` (up to
      float rounding).
    """
    model = ContactCVAE(config)
    v = {"params": params}
    idx = jnp.clip(point_index, 0, af.shape[0] - 1)
    return jax.vmap(lambda i, b: model.apply(v, af[i], b, method=ContactCVAE.head)[1])(idx, bz)


def sample_one(params: Any, config: ContactConfig, inputs: ContactInputs, key: jax.Array
               ) -> tuple[jax.Array, jax.Array]:
    """One latent sample, computed from scratch (the reference for `ensemble`).

    Returns:
      (heat float32 [N], direction float32 [N, 3]).
    """
    model = ContactCVAE(config)
    v = {"params": params}
    f = model.apply(v, inputs, jax.random.PRNGKey(_FPS_KEY_SEED), method=ContactCVAE.condition)
    z = jax.random.normal(key, (config.latent_dim,))
    af = model.apply(v, f, method=ContactCVAE.point_part)
    bz = model.apply(v, z, method=ContactCVAE.latent_part)
    logit, d = model.apply(v, af, bz, method=ContactCVAE.head)
    return jax.nn.sigmoid(logit), d


def make_targets(points: jax.Array, grasp_points: jax.Array, grasp_motion: jax.Array,
                 active: jax.Array, config: ContactConfig) -> tuple[jax.Array, jax.Array]:
    """Gaussian heatmap and direction map for one segment.

    Args:
      points: float [N, 3], world units (P).
      grasp_points: float [2, 3], world units: where each gripper holds the cloth at the
        segment start.
      grasp_motion: float [2, 3], each gripper's displacement over the segment.
      active: bool [2].
      config: uses `heat_sigma` (normalised units).

    Returns:
      (heat float32 [N] = max over active grippers of exp(-d² / 2σ²), d the Euclidean
       distance in normalised units; direction float32 [N, 3]: the unit motion of the
       nearest active gripper, zero where no gripper is active).
    """
    xyz, centre, scale = geometry.normalize_cloud(points.astype(jnp.float32))
    g = (grasp_points - centre) / scale
    d2 = geometry.pairwise_sq_dists(xyz, g)  # [N, 2]
    d2 = jnp.where(active[None, :], d2, jnp.inf)
    heat = jnp.max(jnp.exp(-d2 / (2.0 * config.heat_sigma ** 2)), axis=1)
    nearest = jnp.argmin(d2, axis=1)
    dirs = geometry.safe_normalize(grasp_motion)
    direction = jnp.where(jnp.any(active), 1.0, 0.0) * dirs[nearest]
    return heat, direction


def loss_fn(params: Any, config: ContactConfig, inputs: ContactInputs, heat: jax.Array,
            direction: jax.Array, key: jax.Array, step: jax.Array,
            direction_weight: jax.Array | None = None
            ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The training loss of one segment (vmap + mean over a batch).

    Args:
      heat, direction: targets [N], [N, 3] (`make_targets`).
      direction_weight: [N] weights of the direction term (default `heat`; pass a
        heatmap of only the grippers that move, whose direction is defined).

    Returns:
      (scalar loss, dict of the terms: heat_mse, dir_loss, kl, beta).
    """
    out = ContactCVAE(config).apply({"params": params}, inputs, heat, direction, key)
    pred = jax.nn.sigmoid(out["heat_logit"])
    heat_mse = jnp.mean((1.0 + config.heat_pos_weight * heat) * (pred - heat) ** 2)
    dw = heat if direction_weight is None else direction_weight
    w = dw / jnp.maximum(jnp.sum(dw), 1e-6)
    cos = jnp.sum(out["direction"] * direction, axis=-1)
    dir_loss = jnp.sum(w * (1.0 - cos))
    mu, logvar = out["mu"], out["logvar"]
    kl = 0.5 * jnp.sum(jnp.exp(logvar) + mu ** 2 - 1.0 - logvar)
    beta = config.kl_weight * jnp.minimum(1.0, step / max(config.kl_anneal_steps, 1))
    loss = config.heat_weight * heat_mse + config.direction_weight * dir_loss + beta * kl
    return loss, {"heat_mse": heat_mse, "dir_loss": dir_loss, "kl": kl, "beta": beta}


def segment_from_record(trajectory: jax.Array, grasp_paths: jax.Array, grasp_active: jax.Array,
                        start: jax.Array, end: jax.Array) -> dict[str, jax.Array]:
    """One training segment of a dataset record.

    Args:
      trajectory: float [F, N, 3]; grasp_paths: float [2, F, 3]; grasp_active: bool [2].
      start, end: int frame indices (start < end).

    Returns:
      dict of points [N,3] (frame start), target_points [N,3] (frame end),
      grasp_points [2,3] (gripper positions at start), grasp_motion [2,3], active [2].
    """
    return {
        "points": trajectory[start],
        "target_points": trajectory[end],
        "grasp_points": grasp_paths[:, start],
        "grasp_motion": grasp_paths[:, end] - grasp_paths[:, start],
        "active": grasp_active,
    }


def num_params(params: Any) -> int:
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))


def save_contact(path, params: Any, config: ContactConfig, dtype: str = "float32",
                 metadata: dict[str, Any] | None = None):
    """Writes path.safetensors + path.json (`mfjax.models.checkpoint.save_params`)."""
    from mfjax.models import checkpoint as model_ckpt
    return model_ckpt.save_params(path, params, config, dtype=dtype, metadata=metadata)


def contact_config(path) -> ContactConfig:
    """The ContactConfig of a saved contact model (its JSON only; the parameters unread);
    ValueError on a file that is missing or holds another model."""
    from mfjax.models import checkpoint as model_ckpt
    info = model_ckpt.read_config(path)
    if info.get("config_class") != "ContactConfig":
        raise ValueError(f"{path}: holds a {info.get('config_class')!r}, not a ContactConfig")
    return ContactConfig.from_dict(info["config"])


def load_contact(path) -> tuple[Any, ContactConfig]:
    """(params, ContactConfig) of a saved contact model; ValueError on a file that is
    missing, holds another model, or does not match its config."""
    from mfjax.models import checkpoint as model_ckpt
    config = contact_config(path)
    n = config.sa_levels[0].num_points
    return model_ckpt.load_params(path, lambda k: init_params(config, k, n)), config
