"""Shippable model parameters: a safetensors file of named arrays + a JSON config.

`save_params(stem, params, config)` writes `stem.safetensors` (parameters flattened to
"/"-joined names, float32 or bfloat16) and `stem.json` (the model config, its class
name, the storage dtype, and metadata). `load_params(stem, init_fn)` reads them back and
checks every name and shape against the parameters the config builds, raising a
`ValueError` that lists what is missing, unexpected or mis-shaped.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict


def _stem(path: str | Path) -> Path:
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".safetensors", ".json") else p


def flatten_params(params: Any) -> dict[str, np.ndarray]:
    flat = flatten_dict(jax.device_get(params), sep="/")
    return {k: np.asarray(v) for k, v in flat.items()}


def save_params(path: str | Path, params: Any, config: Any, dtype: str = "float32",
                metadata: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Writes stem.safetensors + stem.json; returns both paths. `config` needs
    `to_dict()`; dtype "bfloat16" halves the file."""
    from safetensors.numpy import save_file
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    stem = _stem(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    flat = flatten_params(params)
    if dtype == "bfloat16":
        import ml_dtypes
        # safetensors.numpy has no bfloat16: store the raw 16-bit patterns as uint16.
        flat = {k: v.astype(ml_dtypes.bfloat16).view(np.uint16) for k, v in flat.items()}
    st = stem.with_suffix(".safetensors")
    tmp = st.with_suffix(".safetensors.tmp")
    save_file(flat, str(tmp))
    tmp.replace(st)
    info = {"config_class": type(config).__name__, "config": config.to_dict(),
            "storage_dtype": dtype, "num_params": int(sum(v.size for v in flat.values())),
            "metadata": metadata or {}}
    js = stem.with_suffix(".json")
    js.write_text(json.dumps(info, indent=2))
    return st, js


def read_config(path: str | Path) -> dict[str, Any]:
    js = _stem(path).with_suffix(".json")
    if not js.is_file():
        raise ValueError(f"{js}: no config file beside the parameters")
    return json.loads(js.read_text())


def check_params(loaded: dict[str, np.ndarray], expected: dict[str, Any], where: str) -> None:
    """Raises ValueError naming every missing, unexpected and mis-shaped parameter."""
    missing = sorted(set(expected) - set(loaded))
    extra = sorted(set(loaded) - set(expected))
    bad = sorted(f"{k}: file {tuple(loaded[k].shape)} vs model {tuple(expected[k].shape)}"
                 for k in set(loaded) & set(expected)
                 if tuple(loaded[k].shape) != tuple(expected[k].shape))
    if missing or extra or bad:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} (e.g. {missing[:5]})")
        if extra:
            parts.append(f"unexpected {len(extra)} (e.g. {extra[:5]})")
        if bad:
            parts.append(f"wrong shape {len(bad)} ({bad[:5]})")
        raise ValueError(f"{where} does not match the model: " + "; ".join(parts))


def load_params(path: str | Path, init_fn: Callable[[jax.Array], Any]) -> Any:
    """Loads parameters and checks them against `jax.eval_shape(init_fn, key)`.

    init_fn: key -> params of the model the file is meant for (e.g.
      `lambda k: init_params(config, k)`); only its shapes are computed.
    Returns the parameter pytree (float32 arrays).
    """
    from safetensors import SafetensorError
    from safetensors.numpy import load_file
    stem = _stem(path)
    st = stem.with_suffix(".safetensors")
    if not st.is_file():
        raise ValueError(f"{st}: no such parameter file")
    info = read_config(stem)
    try:
        flat = load_file(str(st))
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(f"{st}: unreadable parameter file ({e})") from None
    if info.get("storage_dtype") == "bfloat16":
        import ml_dtypes
        flat = {k: v.view(ml_dtypes.bfloat16).astype(np.float32) for k, v in flat.items()}
    expected = flatten_dict(jax.eval_shape(init_fn, jax.random.key(0)), sep="/")
    check_params(flat, expected, str(st))
    for k, v in flat.items():
        if not np.isfinite(v).all():
            raise ValueError(f"{st}: parameter {k} has non-finite values")
    out = {k: np.asarray(v, dtype=expected[k].dtype) for k, v in flat.items()}
    return unflatten_dict(out, sep="/")


def cvae_config(path: str | Path):
    """The CVAEConfig of a saved trajectory CVAE (its JSON only; the parameters unread)."""
    from mfjax.models.trajectory_cvae import CVAEConfig
    info = read_config(path)
    if info.get("config_class") != "CVAEConfig":
        raise ValueError(f"{path}: holds a {info.get('config_class')!r}, not a CVAEConfig")
    return CVAEConfig.from_dict(info["config"])


def load_cvae(path: str | Path):
    """(params, CVAEConfig) of a saved trajectory CVAE."""
    from mfjax.models.trajectory_cvae import init_params
    config = cvae_config(path)
    return load_params(path, lambda k: init_params(config, k)), config
