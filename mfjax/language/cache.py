"""An on-disk cache of sentence embeddings, keyed by encoder and text.

Layout: `<root>/<sha256(encoder cache id)[:16]>/<key[:2]>/<key>.npy` with
`key = sha256(cache id + "\\n" + text)`, one float32 [D] file per text. Each file is
written under a temporary name in the same directory and renamed, so concurrent writers
(several processes encoding the same texts) never leave a half-written file; a file that
does not load as float32 [D] counts as a miss and is rewritten.

The root is `$MFJAX_EMBEDDING_CACHE` if set, else `$XDG_CACHE_HOME/mfjax/embeddings`, else
`~/.cache/mfjax/embeddings`.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from mfjax.language.encoder import TextEncoder, _check_texts


def default_cache_dir() -> Path:
    env = os.environ.get("MFJAX_EMBEDDING_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mfjax" / "embeddings"


def _cache_id(encoder: TextEncoder) -> str:
    return str(getattr(encoder, "cache_id", None) or encoder.name)


class CachedEncoder:
    """Wraps a `TextEncoder`: looks each text up on disk, encodes only the misses.

    Same protocol as the wrapped encoder (`encode`, `name`, `dim`). `hits` / `misses`
    count texts served from / added to the cache by this instance.
    """

    def __init__(self, encoder: TextEncoder, root: str | Path | None = None):
        self.encoder = encoder
        self.name = encoder.name
        self.dim = int(encoder.dim)
        self.cache_id = _cache_id(encoder)
        self.root = Path(root).expanduser() if root is not None else default_cache_dir()
        self.dir = self.root / hashlib.sha256(self.cache_id.encode()).hexdigest()[:16]
        self.hits = 0
        self.misses = 0

    def path_for(self, text: str) -> Path:
        key = hashlib.sha256((self.cache_id + "\n" + text).encode("utf-8")).hexdigest()
        return self.dir / key[:2] / f"{key}.npy"

    def _load(self, path: Path) -> np.ndarray | None:
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError):
            return None
        if arr.dtype != np.float32 or arr.shape != (self.dim,) or not np.all(np.isfinite(arr)):
            return None
        return arr

    def _store(self, path: Path, vec: np.ndarray) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npy")
        try:
            with os.fdopen(fd, "wb") as f:
                np.save(f, np.asarray(vec, np.float32))
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """texts: B strings -> float32 [B, dim]; misses are encoded in one batched call."""
        texts = _check_texts(texts)
        out = np.zeros((len(texts), self.dim), np.float32)
        missing: dict[str, list[int]] = {}
        for i, t in enumerate(texts):
            vec = self._load(self.path_for(t))
            if vec is None:
                missing.setdefault(t, []).append(i)
            else:
                out[i] = vec
                self.hits += 1
        if missing:
            uniq = list(missing)
            vecs = np.asarray(self.encoder.encode(uniq), np.float32)
            if vecs.shape != (len(uniq), self.dim):
                raise ValueError(f"encoder {self.name!r} returned {vecs.shape}, expected "
                                 f"{(len(uniq), self.dim)}")
            for t, v in zip(uniq, vecs):
                out[missing[t]] = v
                self._store(self.path_for(t), v)
                self.misses += 1
        return out
