"""Deterministic data order: the batch of step t depends only on (seed, t)."""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=8)
def _epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


def batch_indices(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Indices [batch_size] of step `step` (0-based): epochs are fresh permutations of
    range(n) seeded by (seed, epoch); a batch never straddles two epochs (the last
    partial batch of each epoch is dropped), so a resumed run sees the same batches."""
    if n < batch_size:
        raise ValueError(f"dataset of {n} records is smaller than the batch size {batch_size}")
    per_epoch = n // batch_size
    epoch, j = divmod(int(step), per_epoch)
    perm = _epoch_permutation(int(n), int(seed), int(epoch))
    return perm[j * batch_size:(j + 1) * batch_size]
