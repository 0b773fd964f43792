"""The language-conditioned point-cloud trajectory CVAE (MetaFold's planner, fixed).

Given the garment's current point cloud P [N, 3] and an instruction embedding [D], the
model generates the next F = num_frames - 1 frames of every point as offsets from P.

Architecture (one instance; batch with `jax.vmap`):
  * PointNet++ (`PointNet2Encoder`) -> per-point features [N, C] and the features of its
    first set-abstraction level's FPS centres [T, C_T] (the "point tokens").
  * Language projection: MLP from any embedding size D to `lang_dim`.
  * Posterior encoder: per token concat(token feature, language, ground-truth offsets of
    the token's point F*3, xyz) -> Linear d_model, plus a learned CLS token -> transformer
    whose self-attention runs ACROSS TOKENS (MetaFold's transformers attended across the
    batch axis, so its posterior ignored the trajectory) -> mu, logvar from CLS.
  * Decoder: per token concat(z, token feature, language, xyz) -> Linear -> transformer
    across tokens -> 3-NN interpolation from the tokens back onto all N points, concat
    with the per-point PointNet++ features -> MLP -> F*3 offsets (zero-initialised, so an
    untrained model predicts a still garment).
  With `num_tokens = 0` every point is a token (attention across all N points, no
  interpolation).

Coordinates: the model works in a normalised frame (centre = centroid of frame 0, scale
= its max radius); `sample_trajectory` normalises and de-normalises inside.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.models.pointnet2 import (PointNet2Encoder, SALevel, SharedMLP,
                                    three_nn_interpolate)


@dataclasses.dataclass(frozen=True)
class CVAEConfig:
    """Static structure of the trajectory CVAE (hashable; saved as JSON).

    Attributes:
      num_points: N, points per cloud.
      num_frames: M, frames per trajectory including frame 0 (the input).
      text_dim: D, size of the instruction embedding (`encoder.dim`).
      lang_dim: size of the projected language feature.
      latent_dim: size of z.
      d_model, num_heads, enc_layers, dec_layers, mlp_ratio: the transformers.
      num_tokens: 0 = attend across all N points; else tokens are the FPS centres of
        the first SA level, so it must equal `sa_levels[0].num_points`.
      sa_levels, global_mlp, fp_mlps: PointNet++ (see `PointNet2Encoder`); radii are in
        normalised units (the cloud's max radius is 1).
      head_mlp: hidden widths of the per-point output MLP.
      dtype: compute dtype of the transformers ("float32" or "bfloat16"); parameters
        stay float32.
      attention: `jax.nn.dot_product_attention` implementation (None = XLA chooses,
        "cudnn" = fused flash attention on NVIDIA GPUs, needs bfloat16).
    """

    num_points: int = 2048
    num_frames: int = 21
    text_dim: int = 384
    lang_dim: int = 128
    latent_dim: int = 64
    d_model: int = 192
    num_heads: int = 4
    enc_layers: int = 3
    dec_layers: int = 3
    mlp_ratio: int = 2
    num_tokens: int = 512
    sa_levels: tuple[SALevel, ...] = (SALevel(512, 0.1, 32, (64, 64, 128)),
                                      SALevel(128, 0.25, 32, (128, 128, 256)))
    global_mlp: tuple[int, ...] = (256, 512)
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128))
    head_mlp: tuple[int, ...] = (192, 192)
    dtype: str = "float32"
    attention: str | None = None

    def __post_init__(self):
        if self.num_tokens not in (0, self.sa_levels[0].num_points):
            raise ValueError(
                f"num_tokens must be 0 (all points) or sa_levels[0].num_points="
                f"{self.sa_levels[0].num_points}, got {self.num_tokens}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model={self.d_model} is not divisible by "
                             f"num_heads={self.num_heads}")
        if self.sa_levels[0].num_points > self.num_points:
            raise ValueError(f"sa_levels[0].num_points={self.sa_levels[0].num_points} "
                             f"exceeds num_points={self.num_points}")
        if self.num_frames < 2:
            raise ValueError(f"num_frames must be >= 2, got {self.num_frames}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")

    @property
    def num_future(self) -> int:
        return self.num_frames - 1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sa_levels"] = [dataclasses.asdict(s) for s in self.sa_levels]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CVAEConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown CVAEConfig fields: {sorted(unknown)}")
        if "sa_levels" in d:
            d["sa_levels"] = tuple(
                SALevel(s["num_points"], s["radius"], s["num_neighbors"], tuple(s["mlp"]))
                for s in d["sa_levels"])
        for name in ("global_mlp", "head_mlp"):
            if name in d:
                d[name] = tuple(d[name])
        if "fp_mlps" in d:
            d["fp_mlps"] = tuple(tuple(m) for m in d["fp_mlps"])
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "CVAEConfig":
        return cls.from_dict(json.loads(text))


class TransformerBlock(nn.Module):
    """Pre-LayerNorm self-attention block over the token axis of x [T, d]."""

    num_heads: int
    mlp_ratio: int
    dtype: Any = jnp.float32
    attention: str | None = None

    @nn.compact
    def __call__(self, x):
        t, d = x.shape
        hd = d // self.num_heads
        h = nn.LayerNorm(dtype=self.dtype, name="ln_attn")(x)
        qkv = nn.Dense(3 * d, dtype=self.dtype, name="qkv")(h).reshape(t, 3, self.num_heads, hd)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        a = jax.nn.dot_product_attention(q, k, v, implementation=self.attention)
        x = x + nn.Dense(d, dtype=self.dtype, name="proj")(a.reshape(t, d))
        h = nn.LayerNorm(dtype=self.dtype, name="ln_mlp")(x)
        h = nn.Dense(self.mlp_ratio * d, dtype=self.dtype, name="mlp_in")(h)
        h = nn.Dense(d, dtype=self.dtype, name="mlp_out")(nn.gelu(h))
        return x + h


class Transformer(nn.Module):
    num_layers: int
    num_heads: int
    mlp_ratio: int
    dtype: Any = jnp.float32
    attention: str | None = None

    @nn.compact
    def __call__(self, x):
        for i in range(self.num_layers):
            x = TransformerBlock(self.num_heads, self.mlp_ratio, self.dtype, self.attention,
                                 name=f"block_{i}")(x)
        return nn.LayerNorm(name="ln_final")(x.astype(jnp.float32))


class TrajectoryCVAE(nn.Module):
    """See the module docstring. All inputs are in the normalised frame.

    Methods (one cloud):
      __call__(points [N,3], offsets [F,N,3], text [D], key) ->
          (pred_offsets [F,N,3], mu [Z], logvar [Z])   # posterior sample, for training
      generate(points [N,3], text [D], key, z_scale=1.0) -> offsets [F,N,3]   # prior
    """

    config: CVAEConfig

    def setup(self):
        c = self.config
        dt = jnp.bfloat16 if c.dtype == "bfloat16" else jnp.float32
        self.backbone = PointNet2Encoder(c.sa_levels, c.global_mlp, c.fp_mlps)
        self.lang_proj = SharedMLP((c.lang_dim, c.lang_dim), final_activation=False)
        self.enc_in = nn.Dense(c.d_model)
        self.cls = self.param("cls", nn.initializers.normal(0.02), (1, c.d_model))
        self.enc_tf = Transformer(c.enc_layers, c.num_heads, c.mlp_ratio, dt, c.attention)
        self.to_stats = nn.Dense(2 * c.latent_dim)
        self.dec_in = nn.Dense(c.d_model)
        self.dec_tf = Transformer(c.dec_layers, c.num_heads, c.mlp_ratio, dt, c.attention)
        self.head = SharedMLP(c.head_mlp)
        self.head_out = nn.Dense(c.num_future * 3, kernel_init=nn.initializers.zeros)

    def _condition(self, points, text, key):
        c = self.config
        if points.shape != (c.num_points, 3):
            raise ValueError(f"points must have shape [{c.num_points}, 3], got {points.shape}")
        if text.shape != (c.text_dim,):
            raise ValueError(f"text embedding must have shape [{c.text_dim}], got {text.shape}")
        feats = self.backbone(points, None, key)
        lang = self.lang_proj(text.astype(jnp.float32))
        if c.num_tokens:
            tok_idx = feats["level0_idx"]
            tok_feat = feats["level0_features"]
        else:
            tok_idx = jnp.arange(c.num_points, dtype=jnp.int32)
            tok_feat = feats["point_features"]
        tok_xyz = points[tok_idx]
        return feats["point_features"], lang, tok_idx, tok_xyz, tok_feat

    def encode_posterior(self, cond, offsets):
        """cond from `_condition`, offsets [F, N, 3] -> (mu [Z], logvar [Z])."""
        c = self.config
        _, lang, tok_idx, tok_xyz, tok_feat = cond
        t = tok_idx.shape[0]
        traj = jnp.transpose(offsets[:, tok_idx], (1, 0, 2)).reshape(t, c.num_future * 3)
        x = jnp.concatenate(
            [tok_feat, jnp.broadcast_to(lang, (t, c.lang_dim)), traj, tok_xyz], axis=-1)
        x = jnp.concatenate([self.cls, self.enc_in(x)], axis=0)
        h = self.enc_tf(x)[0]
        stats = self.to_stats(h)
        mu, logvar = stats[: c.latent_dim], stats[c.latent_dim:]
        return mu, jnp.clip(logvar, -12.0, 8.0)

    def decode(self, cond, z, points):
        """cond, z [Z], points [N, 3] -> offsets [F, N, 3]."""
        c = self.config
        point_feat, lang, tok_idx, tok_xyz, tok_feat = cond
        t = tok_idx.shape[0]
        x = jnp.concatenate([jnp.broadcast_to(z, (t, c.latent_dim)), tok_feat,
                             jnp.broadcast_to(lang, (t, c.lang_dim)), tok_xyz], axis=-1)
        h = self.dec_tf(self.dec_in(x))
        if c.num_tokens:
            h = three_nn_interpolate(points, tok_xyz, h)
        out = self.head_out(self.head(jnp.concatenate([h, point_feat], axis=-1)))
        return jnp.transpose(out.reshape(c.num_points, c.num_future, 3), (1, 0, 2))

    def __call__(self, points, offsets, text, key):
        k_fps, k_z = jax.random.split(key)
        cond = self._condition(points, text, k_fps)
        mu, logvar = self.encode_posterior(cond, offsets)
        z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(k_z, mu.shape)
        return self.decode(cond, z, points), mu, logvar

    def generate(self, points, text, key, z_scale=1.0):
        k_fps, k_z = jax.random.split(key)
        cond = self._condition(points, text, k_fps)
        z = z_scale * jax.random.normal(k_z, (self.config.latent_dim,))
        return self.decode(cond, z, points)


def normalize(points: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """points [N, 3] -> (normalised [N, 3], centre [3], scale []): centre = centroid,
    scale = max distance from it (floored at 1e-6)."""
    centre = jnp.mean(points, axis=0)
    scale = jnp.maximum(jnp.max(jnp.linalg.norm(points - centre, axis=-1)), 1e-6)
    return (points - centre) / scale, centre, scale


def init_params(config: CVAEConfig, key: jax.Array) -> dict:
    """Random parameters of `TrajectoryCVAE(config)`."""
    k1, k2 = jax.random.split(key)
    pts = jnp.zeros((config.num_points, 3)).at[:, 0].set(jnp.linspace(-1, 1, config.num_points))
    off = jnp.zeros((config.num_future, config.num_points, 3))
    txt = jnp.zeros((config.text_dim,))
    # One compiled call: op-by-op (eager) initialisation of the PointNet++ and
    # transformers is tens of seconds on a CPU.
    return jax.jit(TrajectoryCVAE(config).init)(k1, pts, off, txt, k2)


def num_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))


@functools.partial(jax.jit, static_argnames=("config",))
def sample_trajectory(params, config: CVAEConfig, points: jax.Array,
                      text_embedding: jax.Array, key: jax.Array,
                      z_scale: float = 1.0) -> jax.Array:
    """Generate a trajectory from the prior.

    Args:
      params: `TrajectoryCVAE` parameters.
      config: its `CVAEConfig` (static).
      points: float [N, 3], world coordinates (metres), the current observation.
      text_embedding: float [D], the instruction embedding.
      key: PRNG key (FPS start and z).
      z_scale: multiplies the prior sample (0 = the mode).

    Returns:
      float32 [M, N, 3] world coordinates; frame 0 is `points` itself.
    Vmappable over points/text/key (e.g. `jax.vmap(sample_trajectory,
    in_axes=(None, None, 0, 0, 0))`).
    """
    points = jnp.asarray(points, jnp.float32)
    p, centre, scale = normalize(points)
    off = TrajectoryCVAE(config).apply(params, p, text_embedding, key, z_scale,
                                       method=TrajectoryCVAE.generate)
    future = points[None] + off * scale
    return jnp.concatenate([points[None], future], axis=0)
