"""A BERT encoder in Flax (linen), laid out so Hugging Face `BertModel` weights load 1:1.

Only what sentence embedding needs: embeddings, `num_layers` post-LayerNorm transformer
blocks with exact (erf) GELU, no pooler, no dropout (inference only). Shapes:
`input_ids` int32 [B, L], `attention_mask` int32/bool [B, L] -> hidden float32 [B, L, H].
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn


@dataclasses.dataclass(frozen=True)
class BertConfig:
    """The fields of a Hugging Face BERT `config.json` that the forward pass uses."""

    vocab_size: int = 30522
    hidden_size: int = 384
    num_layers: int = 6
    num_heads: int = 12
    intermediate_size: int = 1536
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12
    hidden_act: str = "gelu"

    @classmethod
    def from_json(cls, path: str | Path) -> "BertConfig":
        cfg = json.loads(Path(path).read_text())
        if cfg.get("model_type", "bert") != "bert":
            raise ValueError(f"{path}: model_type {cfg.get('model_type')!r} is not 'bert'")
        if cfg.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError(f"{path}: only absolute position embeddings are supported")
        act = cfg.get("hidden_act", "gelu")
        if act not in ("gelu", "gelu_new", "relu"):
            raise ValueError(f"{path}: unsupported hidden_act {act!r}")
        out = cls(
            vocab_size=int(cfg["vocab_size"]),
            hidden_size=int(cfg["hidden_size"]),
            num_layers=int(cfg["num_hidden_layers"]),
            num_heads=int(cfg["num_attention_heads"]),
            intermediate_size=int(cfg["intermediate_size"]),
            max_position_embeddings=int(cfg["max_position_embeddings"]),
            type_vocab_size=int(cfg["type_vocab_size"]),
            layer_norm_eps=float(cfg["layer_norm_eps"]),
            hidden_act=act,
        )
        if out.hidden_size % out.num_heads:
            raise ValueError(f"{path}: hidden_size {out.hidden_size} not divisible by "
                             f"num_attention_heads {out.num_heads}")
        return out


def _activation(name: str):
    if name == "gelu":  # HF "gelu" is the exact erf form
        return lambda x: nn.gelu(x, approximate=False)
    if name == "gelu_new":
        return lambda x: nn.gelu(x, approximate=True)
    return nn.relu


class BertLayer(nn.Module):
    """One post-LN transformer block (self-attention, then the feed-forward part)."""

    config: BertConfig
    precision: Any = None

    @nn.compact
    def __call__(self, x, bias):
        """x: [B, L, H]; bias: [B, 1, 1, L] additive attention bias (0 or very negative).

        Returns (x', None): the (carry, output) pair `nn.scan` expects.
        """
        c = self.config
        dense = lambda n, name: nn.Dense(n, precision=self.precision, name=name)
        ln = lambda name: nn.LayerNorm(epsilon=c.layer_norm_eps, use_fast_variance=False,
                                       name=name)
        b, l, h = x.shape
        d = h // c.num_heads
        split = lambda t: t.reshape(b, l, c.num_heads, d)
        q = split(dense(h, "query")(x))
        k = split(dense(h, "key")(x))
        v = split(dense(h, "value")(x))
        scores = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=self.precision)
        scores = scores / np.sqrt(d).astype(np.float32) + bias
        probs = jax.nn.softmax(scores, axis=-1)
        ctx = jnp.einsum("bhqk,bkhd->bqhd", probs, v, precision=self.precision)
        attn = dense(h, "attention_output")(ctx.reshape(b, l, h))
        x = ln("attention_layernorm")(attn + x)
        inter = _activation(c.hidden_act)(dense(c.intermediate_size, "intermediate")(x))
        out = dense(h, "output")(inter)
        return ln("output_layernorm")(out + x), None


class Bert(nn.Module):
    """BERT without the pooler: token ids -> last hidden states."""

    config: BertConfig
    precision: Any = None

    @nn.compact
    def __call__(self, input_ids, attention_mask, token_type_ids=None):
        """input_ids, attention_mask, token_type_ids: int [B, L] -> float32 [B, L, H]."""
        c = self.config
        if token_type_ids is None:
            token_type_ids = jnp.zeros_like(input_ids)
        positions = jnp.arange(input_ids.shape[1])[None, :]
        x = (nn.Embed(c.vocab_size, c.hidden_size, name="word_embeddings")(input_ids)
             + nn.Embed(c.max_position_embeddings, c.hidden_size,
                        name="position_embeddings")(positions)
             + nn.Embed(c.type_vocab_size, c.hidden_size,
                        name="token_type_embeddings")(token_type_ids))
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, use_fast_variance=False,
                         name="embeddings_layernorm")(x)
        # The same additive mask as HF: (1 - mask) * finfo(float32).min.
        mask = attention_mask.astype(jnp.float32)[:, None, None, :]
        bias = (1.0 - mask) * jnp.finfo(jnp.float32).min
        # One layer body scanned over stacked weights: one compile of the block, not six.
        layers = nn.scan(BertLayer, variable_axes={"params": 0}, split_rngs={"params": True},
                         in_axes=nn.broadcast, length=c.num_layers)
        x, _ = layers(c, self.precision, name="layers")(x, bias)
        return x


def load_bert_params(weights: dict[str, np.ndarray], config: BertConfig) -> dict:
    """Maps a Hugging Face `BertModel` state dict (numpy) onto `Bert`'s parameter tree.

    Raises ValueError naming the first missing tensor or the first shape mismatch.
    """
    prefix = "bert." if any(k.startswith("bert.") for k in weights) else ""

    def get(name, shape):
        key = prefix + name
        if key not in weights:
            raise ValueError(f"weights are missing tensor {key!r}")
        arr = np.asarray(weights[key], dtype=np.float32)
        if arr.shape != tuple(shape):
            raise ValueError(f"tensor {key!r} has shape {arr.shape}, expected {tuple(shape)}")
        return arr

    h, i_sz = config.hidden_size, config.intermediate_size

    def dense(name, n_in, n_out):  # torch Linear stores [out, in]
        return {"kernel": get(f"{name}.weight", (n_out, n_in)).T.copy(),
                "bias": get(f"{name}.bias", (n_out,))}

    def layernorm(name):
        return {"scale": get(f"{name}.weight", (h,)), "bias": get(f"{name}.bias", (h,))}

    params = {
        "word_embeddings": {"embedding": get("embeddings.word_embeddings.weight",
                                             (config.vocab_size, h))},
        "position_embeddings": {"embedding": get("embeddings.position_embeddings.weight",
                                                 (config.max_position_embeddings, h))},
        "token_type_embeddings": {"embedding": get("embeddings.token_type_embeddings.weight",
                                                   (config.type_vocab_size, h))},
        "embeddings_layernorm": layernorm("embeddings.LayerNorm"),
    }
    per_layer = []
    for n in range(config.num_layers):
        p = f"encoder.layer.{n}."
        per_layer.append({
            "query": dense(p + "attention.self.query", h, h),
            "key": dense(p + "attention.self.key", h, h),
            "value": dense(p + "attention.self.value", h, h),
            "attention_output": dense(p + "attention.output.dense", h, h),
            "attention_layernorm": layernorm(p + "attention.output.LayerNorm"),
            "intermediate": dense(p + "intermediate.dense", h, i_sz),
            "output": dense(p + "output.dense", i_sz, h),
            "output_layernorm": layernorm(p + "output.LayerNorm"),
        })
    # Stacked along a leading layer axis for the scanned block.
    params["layers"] = jax.tree.map(lambda *xs: np.stack(xs), *per_layer)
    return {"params": params}
