"""Reading datasets: lazy, memory-mapped, deterministic batches per (seed, epoch)."""

from __future__ import annotations

import json
import os
from typing import Any, Iterator, Sequence

import numpy as np

from mfjax.dataset import format as fmt


def load_manifest(root: str) -> dict[str, Any]:
    path = os.path.join(os.fspath(root), "manifest.json")
    try:
        with open(path, "rb") as f:
            manifest = json.loads(f.read())
    except FileNotFoundError:
        raise ValueError(f"{root}: no manifest.json (not a dataset, or generation not finalized)") from None
    except ValueError as e:
        raise ValueError(f"{path}: unreadable manifest: {e}") from None
    if manifest.get("format") != fmt.FORMAT_NAME:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {fmt.FORMAT_NAME!r}")
    if manifest.get("version") != fmt.FORMAT_VERSION:
        raise ValueError(f"{path}: version {manifest.get('version')!r}, expected {fmt.FORMAT_VERSION}")
    return manifest


def dataset_roots(root: str | os.PathLike | Sequence[str | os.PathLike]) -> tuple[str, ...]:
    """The dataset directories named by `root`: one path, or a sequence of them.

    ValueError if there are none, or if one directory is named twice (its records would
    count double).
    """
    roots = ([os.fspath(root)] if isinstance(root, (str, os.PathLike))
             else [os.fspath(r) for r in root])
    if not roots:
        raise ValueError("no dataset root given")
    seen: dict[str, str] = {}
    for r in roots:
        key = os.path.realpath(r)
        if key in seen:
            raise ValueError(f"dataset {r!r} is given twice (as {seen[key]!r} too)")
        seen[key] = r
    return tuple(roots)


def absolute_roots(root) -> str | list[str]:
    """`root` (one dataset directory or several) as absolute paths, for a run's config."""
    roots = [os.path.abspath(r) for r in dataset_roots(root)]
    return roots[0] if len(roots) == 1 else roots


def _check_compatible(roots: Sequence[str], manifests: Sequence[dict[str, Any]]) -> None:
    """ValueError naming the roots whose records cannot share one reader: other dims (N, F,
    K, P, ...), or the same generation config (which holds the seed: the same records
    twice)."""
    first = manifests[0]
    root_of_config: dict[str, str] = {}
    for r, m in zip(roots, manifests):
        if dict(m["dims"]) != dict(first["dims"]):
            raise ValueError(f"datasets {roots[0]!r} and {r!r} differ in their dims "
                             f"({first['dims']} vs {m['dims']}); regenerate one to match")
        sha = m.get("config_sha256")
        if sha is None:
            continue
        if sha in root_of_config:
            raise ValueError(f"datasets {root_of_config[sha]!r} and {r!r} have the same "
                             "generation config and seed: they hold the same records")
        root_of_config[sha] = r


class TrajectoryDataset:
    """The records of one split of one or more dataset roots, read lazily through memory maps.

    Args:
      root: a dataset directory written by `ShardWriter` / `write_dataset`, or a sequence of
        them with equal dims (their records are concatenated in order; each keeps the
        train/test split it was written with).
      split: "train", "test" or "all".

    `get(i)` returns one record (arrays without a batch axis, strings as `str`);
    `get([i, j, ...])` returns a batch (arrays with a leading batch axis, strings as a
    `np.ndarray` of `str`). Arrays are copies read from the memory maps, with the shapes and
    dtypes of `format.ARRAY_FIELDS` (and `format.FULL_RES_FIELDS` when the dataset has
    them: `has_full_res`; `full_trajectory` [F, V, 3] is every mesh vertex per frame, rows
    >= `num_vertices` zero).
    """

    def __init__(self, root: str | os.PathLike | Sequence[str | os.PathLike],
                 split: str = "train"):
        if split not in fmt.SPLITS + ("all",):
            raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
        self.roots = dataset_roots(root)
        self.root = ", ".join(self.roots)
        self.split = split
        self.manifests = [load_manifest(r) for r in self.roots]
        self.manifest = self.manifests[0]
        self.dims = dict(self.manifest["dims"])
        _check_compatible(self.roots, self.manifests)
        self.array_fields = fmt.array_fields(self.dims)
        # (root, shard info) over every root in order: the records of root 0, then root 1, ...
        self._shards = [(r, info) for r, m in zip(self.roots, self.manifests)
                        for info in m["shards"]]
        self._maps: dict[int, dict[str, np.ndarray]] = {}
        shard_of, row_of = [], []
        strings: dict[str, list[str]] = {k: [] for k in fmt.STRING_FIELDS}
        for s, (r_root, info) in enumerate(self._shards):
            with open(os.path.join(r_root, info["path"], "strings.json"), "rb") as f:
                sstr = json.loads(f.read())
            for r in range(int(info["num_records"])):
                if split == "all" or sstr["split"][r] == split:
                    shard_of.append(s)
                    row_of.append(r)
                    for k in fmt.STRING_FIELDS:
                        strings[k].append(sstr[k][r])
        self._shard_of = np.asarray(shard_of, dtype=np.int64)
        self._row_of = np.asarray(row_of, dtype=np.int64)
        self._strings = {k: np.asarray(v, dtype=str) for k, v in strings.items()}

    @property
    def has_full_res(self) -> bool:
        """Whether the records hold the full-resolution vertices (`full_trajectory`)."""
        return fmt.has_full_res(self.dims)

    def __len__(self) -> int:
        return int(self._shard_of.shape[0])

    @property
    def category(self) -> np.ndarray:
        return self._strings["category"]

    @property
    def task_id(self) -> np.ndarray:
        return self._strings["task_id"]

    @property
    def text(self) -> np.ndarray:
        return self._strings["text"]

    def _arrays(self, shard: int) -> dict[str, np.ndarray]:
        m = self._maps.get(shard)
        if m is None:
            r_root, info = self._shards[shard]
            d = os.path.join(r_root, info["path"])
            m = {name: np.load(os.path.join(d, f"{name}.npy"), mmap_mode="r", allow_pickle=False)
                 for name in self.array_fields}
            self._maps[shard] = m
        return m

    def field(self, name: str, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """One array field for `indices` (all records when None), without reading the others."""
        if name in self._strings:
            idx = np.arange(len(self)) if indices is None else self._check_indices(indices)
            return self._strings[name][idx]
        if name not in self.array_fields:
            raise ValueError(self._unknown(name))
        idx = np.arange(len(self)) if indices is None else self._check_indices(indices)
        return self._gather([name], idx)[name]

    def _unknown(self, name: str) -> str:
        if name in fmt.FULL_RES_FIELDS:
            return (f"field {name!r}: {self.root} has no full-resolution vertices (generate "
                    "it with `experiments.gen_data --full-res`)")
        return f"unknown field {name!r}"

    def _check_indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            if idx.size == 0:
                return np.zeros((0,), np.int64)
            raise ValueError(f"indices must be a 1-D integer sequence, got shape {idx.shape} dtype {idx.dtype}")
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise ValueError(f"index out of range for a dataset of {n} records")
        return np.where(idx < 0, idx + n, idx).astype(np.int64)

    def _gather(self, names: Sequence[str], idx: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for name in names:
            dtype, shape = self.array_fields[name]
            out[name] = np.empty((idx.shape[0],) + fmt.resolve_shape(shape, self.dims), dtype=dtype)
        shards = self._shard_of[idx]
        for s in np.unique(shards):
            pos = np.nonzero(shards == s)[0]
            rows = self._row_of[idx[pos]]
            order = np.argsort(rows, kind="stable")  # read rows in file order
            arrays = self._arrays(int(s))
            for name in names:
                out[name][pos[order]] = arrays[name][rows[order]]
        return out

    def get(self, indices: int | Sequence[int] | np.ndarray,
            fields: Sequence[str] | None = None) -> dict[str, Any]:
        """Records at `indices` (an int gives one record without the batch axis)."""
        single = isinstance(indices, (int, np.integer))
        idx = self._check_indices([indices] if single else indices)
        names = list(self.array_fields) + list(fmt.STRING_FIELDS) if fields is None else list(fields)
        for n in names:
            if n not in self.array_fields and n not in fmt.STRING_FIELDS:
                raise ValueError(self._unknown(n))
        out: dict[str, Any] = self._gather([n for n in names if n in self.array_fields], idx)
        for n in names:
            if n in fmt.STRING_FIELDS:
                out[n] = self._strings[n][idx]
        if single:
            out = {k: (str(v[0]) if k in fmt.STRING_FIELDS else v[0]) for k, v in out.items()}
        return out

    def num_batches(self, batch_size: int, drop_last: bool = True, process_count: int = 1) -> int:
        g = int(batch_size) * int(process_count)
        return len(self) // g if drop_last else -(-len(self) // g)

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """The permutation of record indices for (seed, epoch); the same on every host."""
        return np.random.default_rng([int(seed), int(epoch)]).permutation(len(self))

    def iterate_batches(self, batch_size: int, seed: int, epoch: int, drop_last: bool = True,
                        process_index: int = 0, process_count: int = 1, start_batch: int = 0,
                        fields: Sequence[str] | None = None) -> Iterator[dict[str, Any]]:
        """Yield this process's batches of one epoch, in a deterministic order per (seed, epoch).

        The epoch order is `epoch_order(seed, epoch)`; global batch b holds records
        `order[b*G:(b+1)*G]` with G = batch_size * process_count, and process p gets the
        slice `[p*batch_size:(p+1)*batch_size]` of it. With `drop_last` the trailing partial
        global batch is dropped, so every process sees the same number of full batches;
        without it the remainder is split in contiguous slices (possibly empty ones, which
        are skipped). `start_batch` skips the first batches (resuming mid-epoch).
        """
        batch_size, process_count, process_index = int(batch_size), int(process_count), int(process_index)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"need 0 <= process_index < process_count, got {process_index}/{process_count}")
        order = self.epoch_order(seed, epoch)
        g = batch_size * process_count
        nb = self.num_batches(batch_size, drop_last, process_count)
        for b in range(int(start_batch), nb):
            chunk = order[b * g:(b + 1) * g]
            if chunk.shape[0] == g:
                mine = chunk[process_index * batch_size:(process_index + 1) * batch_size]
            else:
                per = -(-chunk.shape[0] // process_count)
                mine = chunk[process_index * per:(process_index + 1) * per]
            if mine.shape[0]:
                yield self.get(mine, fields=fields)
