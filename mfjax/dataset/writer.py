"""Writing datasets: atomic, checksummed, resumable shards and a final manifest.

A generation run calls, for each shard index it owns::

    writer = ShardWriter(root, config)          # config: JSON-able, includes the seed
    for i in range(num_shards):
        if not writer.done(i):                  # present, same config, checksums match
            writer.write(i, make_records(i))    # atomic: temp dir, then rename
    writer.finalize(num_shards)                 # manifest.json, written last

A run killed at any point and started again with the same config skips the shards that are
complete and valid and regenerates the rest, so it ends with the same bytes as an
uninterrupted run. A different config in an existing root is refused.
"""

from __future__ import annotations

import json
import os
import shutil
from typing import Any, Iterable, Sequence

import numpy as np

from mfjax.dataset import format as fmt


def unstack(batch: dict[str, Any]) -> list[dict[str, Any]]:
    """A dict of fields stacked on axis 0 -> a list of per-record dicts."""
    try:
        sizes = {k: len(v) for k, v in batch.items()}
    except TypeError:
        raise ValueError("a batch must hold sequences/arrays with a leading batch axis") from None
    if len(set(sizes.values())) != 1:
        raise ValueError(f"batch fields have different leading sizes: {sizes}")
    n = next(iter(sizes.values()), 0)
    return [{k: v[i] for k, v in batch.items()} for i in range(n)]


def _shard_name(index: int) -> str:
    return f"{int(index):05d}"


class ShardWriter:
    """Writes shards of records under `root` for one generation `config`.

    Args:
      root: dataset directory (created if missing).
      config: JSON-serialisable generation config (include the seed: it is recorded as the
        dataset's seed). Its hash, with the split rule, identifies the dataset.
      split: the `SplitRule` assigning "train"/"test" from each record's garment id.
    """

    def __init__(self, root: str, config: dict[str, Any], split: fmt.SplitRule | None = None):
        self.root = os.fspath(root)
        self.split = split if split is not None else fmt.SplitRule()
        try:
            fmt.canonical_json(config)
        except (TypeError, ValueError) as e:
            raise ValueError(f"config must be JSON-serialisable without NaN: {e}") from None
        self.config = json.loads(fmt.canonical_json(config))
        self.config_sha256 = fmt.config_hash(self.config, self.split)
        os.makedirs(os.path.join(self.root, "shards"), exist_ok=True)
        cfg_path = os.path.join(self.root, "config.json")
        body = fmt.canonical_json({"config": self.config, "split": self.split.to_json(),
                                   "config_sha256": self.config_sha256})
        if os.path.exists(cfg_path):
            try:
                old = json.loads(open(cfg_path, "rb").read())
                old_hash = old.get("config_sha256")
            except (OSError, ValueError):
                old_hash = None
            if old_hash is not None and old_hash != self.config_sha256:
                raise ValueError(
                    f"{self.root} holds a dataset written with a different config "
                    f"(config_sha256 {old_hash[:12]} != {self.config_sha256[:12]}); "
                    "use a new directory or the original config")
            if old_hash is None or open(cfg_path, "rb").read() != body:
                fmt.write_bytes_atomic(cfg_path, body)
        else:
            fmt.write_bytes_atomic(cfg_path, body)

    def shard_dir(self, index: int) -> str:
        return os.path.join(self.root, "shards", _shard_name(index))

    def _read_shard_meta(self, index: int) -> dict[str, Any] | None:
        try:
            with open(os.path.join(self.shard_dir(index), "shard.json"), "rb") as f:
                return json.loads(f.read())
        except (OSError, ValueError):
            return None

    def done(self, index: int) -> bool:
        """True when shard `index` is present, written with this config, and its checksums match."""
        meta = self._read_shard_meta(index)
        if meta is None or meta.get("config_sha256") != self.config_sha256:
            return False
        if meta.get("index") != int(index):
            return False
        d = self.shard_dir(index)
        if set(meta.get("files", {})) != set(fmt.shard_files(meta.get("dims") or {})):
            return False
        for name, info in meta.get("files", {}).items():
            p = os.path.join(d, name)
            try:
                if os.path.getsize(p) != info["bytes"] or fmt.sha256_file(p) != info["sha256"]:
                    return False
            except OSError:
                return False
        return True

    def write(self, index: int, records: Sequence[dict[str, Any]] | dict[str, Any]) -> dict[str, Any]:
        """Validate and write `records` as shard `index` (atomically). Returns the shard meta.

        Each record holds the array fields of `format.ARRAY_FIELDS` (and optionally all of
        `format.FULL_RES_FIELDS`, the same in every record) and the strings `category`,
        `task_id`, `text`; the split is assigned from `garment_id`. A dict of
        fields stacked on a leading batch axis (e.g. a jitted generator's output, strings as
        lists) is accepted too.
        """
        index = int(index)
        if index < 0:
            raise ValueError(f"shard index must be >= 0, got {index}")
        if isinstance(records, dict):  # a batch: every field stacked on axis 0
            records = unstack(records)
        records = list(records)
        if not records:
            raise ValueError(f"shard {index}: no records to write")
        dims = fmt.infer_dims(records[0])
        checked = [fmt.check_record(r, dims, where=f"shard {index} record {j}")
                   for j, r in enumerate(records)]
        for r in checked:
            r["split"] = self.split.of(int(r["garment_id"]))

        final = self.shard_dir(index)
        tmp = os.path.join(self.root, "shards", f".tmp-{_shard_name(index)}-{os.getpid()}")
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        os.makedirs(tmp)
        files: dict[str, dict[str, Any]] = {}
        for name, (dtype, _) in fmt.array_fields(dims).items():
            arr = np.ascontiguousarray(np.stack([r[name] for r in checked]).astype(dtype, copy=False))
            path = os.path.join(tmp, f"{name}.npy")
            with open(path, "wb") as f:
                np.save(f, arr, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            files[f"{name}.npy"] = {"shape": list(arr.shape), "dtype": dtype,
                                    "bytes": os.path.getsize(path), "sha256": fmt.sha256_file(path)}
        strings = {name: [r[name] for r in checked] for name in fmt.STRING_FIELDS}
        spath = os.path.join(tmp, "strings.json")
        with open(spath, "wb") as f:
            f.write(fmt.canonical_json(strings))
        files["strings.json"] = {"bytes": os.path.getsize(spath), "sha256": fmt.sha256_file(spath)}
        meta = {"index": index, "num_records": len(checked), "dims": dims,
                "config_sha256": self.config_sha256, "files": files}
        with open(os.path.join(tmp, "shard.json"), "wb") as f:
            f.write(fmt.canonical_json(meta))
            f.flush()
            os.fsync(f.fileno())
        if os.path.exists(final):  # stale or corrupt: move aside, then replace
            stale = os.path.join(self.root, "shards", f".stale-{_shard_name(index)}-{os.getpid()}")
            os.replace(final, stale)
            shutil.rmtree(stale)
        os.replace(tmp, final)
        return meta

    def finalize(self, num_shards: int) -> dict[str, Any]:
        """Check shards 0..num_shards-1 are done, write `manifest.json` (atomically), return it.

        Raises ValueError listing missing/invalid shards or stray shard directories.
        """
        num_shards = int(num_shards)
        bad = [i for i in range(num_shards) if not self.done(i)]
        if bad:
            raise ValueError(f"cannot finalize {self.root}: shards missing or invalid: {bad[:20]}"
                             + (" ..." if len(bad) > 20 else ""))
        shards_root = os.path.join(self.root, "shards")
        for name in sorted(os.listdir(shards_root)):  # leftovers of killed runs
            if name.startswith(".tmp-") or name.startswith(".stale-"):
                shutil.rmtree(os.path.join(shards_root, name), ignore_errors=True)
        expected = {_shard_name(i) for i in range(num_shards)}
        stray = sorted(set(os.listdir(shards_root)) - expected)
        if stray:
            raise ValueError(f"cannot finalize {self.root}: stray entries in shards/: {stray[:20]}")

        shards, dims = [], None
        counts = {s: 0 for s in fmt.SPLITS}
        garments: dict[str, set[int]] = {s: set() for s in fmt.SPLITS}
        categories: dict[str, int] = {}
        for i in range(num_shards):
            meta = self._read_shard_meta(i)
            if dims is None:
                dims = meta["dims"]
            elif meta["dims"] != dims:
                raise ValueError(f"shard {i} has dims {meta['dims']}, shard 0 has {dims}")
            with open(os.path.join(self.shard_dir(i), "strings.json"), "rb") as f:
                strings = json.loads(f.read())
            gid = np.load(os.path.join(self.shard_dir(i), "garment_id.npy"))
            for s, g, c in zip(strings["split"], gid.tolist(), strings["category"]):
                counts[s] += 1
                garments[s].add(int(g))
                categories[c] = categories.get(c, 0) + 1
            shards.append({"index": i, "path": f"shards/{_shard_name(i)}",
                           "num_records": meta["num_records"], "files": meta["files"],
                           "shard_json_sha256": fmt.sha256_file(
                               os.path.join(self.shard_dir(i), "shard.json"))})
        manifest = {
            "format": fmt.FORMAT_NAME,
            "version": fmt.FORMAT_VERSION,
            "config": self.config,
            "config_sha256": self.config_sha256,
            "seed": self.config.get("seed"),
            "dims": dims if dims is not None else {},
            "fields": {name: {"dtype": d, "shape": list(s)}
                       for name, (d, s) in fmt.array_fields(dims or {}).items()},
            "string_fields": list(fmt.STRING_FIELDS),
            "split": self.split.to_json(),
            "num_records": int(sum(counts.values())),
            "num_records_per_split": counts,
            "num_records_per_category": dict(sorted(categories.items())),
            "garment_ids": {s: sorted(garments[s]) for s in fmt.SPLITS},
            "shards": shards,
        }
        fmt.write_bytes_atomic(os.path.join(self.root, "manifest.json"), fmt.canonical_json(manifest))
        return manifest


def write_dataset(root: str, records: Iterable[dict[str, Any]], config: dict[str, Any],
                  records_per_shard: int = 64, split: fmt.SplitRule | None = None) -> dict[str, Any]:
    """Write `records` (in order) as shards of `records_per_shard` and a manifest; return it.

    Resumable like `ShardWriter`: shards already present and valid are not rewritten.
    """
    if int(records_per_shard) < 1:
        raise ValueError(f"records_per_shard must be >= 1, got {records_per_shard}")
    records = list(records)
    if not records:
        raise ValueError("write_dataset: no records")
    writer = ShardWriter(root, config, split=split)
    n = int(records_per_shard)
    num_shards = (len(records) + n - 1) // n
    for i in range(num_shards):
        if not writer.done(i):
            writer.write(i, records[i * n:(i + 1) * n])
    return writer.finalize(num_shards)
