"""`validate_dataset(root)`: every problem of a dataset root, as a list of sentences."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from mfjax.dataset import format as fmt
from mfjax.garments.garment import CATEGORIES


def _validate_shard(root: str, info: dict[str, Any], dims: dict[str, int],
                    rule: fmt.SplitRule, config_sha: str) -> tuple[list[str], dict[str, Any]]:
    """Problems of one manifest shard entry, and what it holds (for the dataset-level checks)."""
    problems: list[str] = []
    seen: dict[str, Any] = {"split": [], "garment_id": [], "category": []}
    where = f"shard {info.get('index')} ({info.get('path')})"
    d = os.path.join(root, str(info.get("path", "")))
    if not os.path.isdir(d):
        return [f"{where}: directory missing"], seen
    try:
        with open(os.path.join(d, "shard.json"), "rb") as f:
            meta = json.loads(f.read())
    except (OSError, ValueError) as e:
        return [f"{where}: shard.json unreadable ({e})"], seen
    if meta.get("config_sha256") != config_sha:
        problems.append(f"{where}: written with another config (config_sha256 mismatch)")
    if fmt.sha256_file(os.path.join(d, "shard.json")) != info.get("shard_json_sha256"):
        problems.append(f"{where}: shard.json checksum differs from the manifest")
    if meta.get("files") != info.get("files") or meta.get("num_records") != info.get("num_records"):
        problems.append(f"{where}: shard.json disagrees with the manifest entry")
    if meta.get("dims") != dims:
        problems.append(f"{where}: dims {meta.get('dims')} != manifest dims {dims}")
    n = int(info.get("num_records", -1))
    files = info.get("files", {})
    want_files = fmt.shard_files(dims)
    if set(files) != set(want_files):
        problems.append(f"{where}: lists files {sorted(files)}, expected {sorted(want_files)}")
    corrupt = set()
    for name, finfo in sorted(files.items()):
        p = os.path.join(d, name)
        if not os.path.isfile(p):
            problems.append(f"{where}: file {name} missing")
            corrupt.add(name)
            continue
        if os.path.getsize(p) != finfo.get("bytes"):
            problems.append(f"{where}: file {name} has {os.path.getsize(p)} bytes, manifest says {finfo.get('bytes')}")
            corrupt.add(name)
        elif fmt.sha256_file(p) != finfo.get("sha256"):
            problems.append(f"{where}: file {name} checksum mismatch (corrupt)")
            corrupt.add(name)
    arrays: dict[str, np.ndarray] = {}
    for name, (dtype, shape) in fmt.array_fields(dims).items():
        fname = f"{name}.npy"
        if fname not in files:
            problems.append(f"{where}: field {name} not listed")
            continue
        if fname in corrupt:
            continue
        try:
            a = np.load(os.path.join(d, fname), mmap_mode="r", allow_pickle=False)
        except Exception as e:  # a corrupt header
            problems.append(f"{where}: {fname} unreadable ({e})")
            continue
        want = (n,) + fmt.resolve_shape(shape, dims)
        if a.dtype != np.dtype(dtype):
            problems.append(f"{where}: {name} dtype {a.dtype}, expected {dtype}")
        if a.shape != want:
            problems.append(f"{where}: {name} shape {a.shape}, expected {want}")
            continue
        if name in fmt.FLOAT_FIELDS:
            bad = ~np.isfinite(a).reshape(n, -1).all(axis=1) if n else np.zeros(0, bool)
            if bad.any():
                problems.append(f"{where}: {name} has non-finite values in records {np.nonzero(bad)[0][:10].tolist()}")
        arrays[name] = a
    if "vertex_ids" in arrays and n and arrays["vertex_ids"].min() < 0:
        problems.append(f"{where}: negative vertex_ids")
    if "grasp_vertex_ids" in arrays and n and arrays["grasp_vertex_ids"].min() < -1:
        problems.append(f"{where}: grasp_vertex_ids below -1")
    if "stage" in arrays and n and arrays["stage"].min() < 0:
        problems.append(f"{where}: negative stage")
    if "num_vertices" in arrays and "full_trajectory" in arrays and n:
        nv = np.asarray(arrays["num_vertices"])
        if nv.min() < 1 or nv.max() > dims["V"]:
            problems.append(f"{where}: num_vertices outside [1, V = {dims['V']}]")
        else:
            full = arrays["full_trajectory"]
            pad = [r for r in range(n) if np.any(full[r, :, int(nv[r]):] != 0.0)]
            if pad:
                problems.append(f"{where}: full_trajectory padding rows (>= num_vertices) not "
                                f"zero in records {pad[:10]}")
            hi = [r for r in range(n) if ("vertex_ids" in arrays and arrays["vertex_ids"][r].max() >= nv[r])
                  or ("grasp_vertex_ids" in arrays and arrays["grasp_vertex_ids"][r].max() >= nv[r])]
            if hi:
                problems.append(f"{where}: vertex ids >= num_vertices in records {hi[:10]}")
            if "trajectory" in arrays and "vertex_ids" in arrays:
                off = [r for r in range(n) if not np.array_equal(
                    full[r][:, np.asarray(arrays["vertex_ids"][r])], arrays["trajectory"][r])]
                if off:
                    problems.append(f"{where}: trajectory differs from full_trajectory at "
                                    f"vertex_ids in records {off[:10]}")
    if "strings.json" in corrupt or "strings.json" not in files:
        if "strings.json" not in files:
            problems.append(f"{where}: strings.json not listed")
        return problems, seen
    try:
        with open(os.path.join(d, "strings.json"), "rb") as f:
            strings = json.loads(f.read())
    except (OSError, ValueError) as e:
        problems.append(f"{where}: strings.json unreadable ({e})")
        return problems, seen
    for k in fmt.STRING_FIELDS:
        v = strings.get(k)
        if not isinstance(v, list) or len(v) != n or not all(isinstance(s, str) for s in v):
            problems.append(f"{where}: string field {k} is not a list of {n} strings")
            return problems, seen
    bad_cat = sorted({c for c in strings["category"] if c not in CATEGORIES})
    if bad_cat:
        problems.append(f"{where}: unknown categories {bad_cat}")
    bad_split = sorted({s for s in strings["split"] if s not in fmt.SPLITS})
    if bad_split:
        problems.append(f"{where}: unknown split names {bad_split}")
    if "garment_id" in arrays:
        gid = np.asarray(arrays["garment_id"]).tolist()
        wrong = [r for r, (g, s) in enumerate(zip(gid, strings["split"])) if rule.of(g) != s]
        if wrong:
            problems.append(f"{where}: records {wrong[:10]} have a split that disagrees with the split rule")
        seen["garment_id"] = gid
    seen["split"] = strings["split"]
    seen["category"] = strings["category"]
    return problems, seen


def validate_dataset(root: str) -> list[str]:
    """Check a dataset root; return the problems found (an empty list when it is sound).

    Checks: the manifest parses and has the right format/version; every shard directory and
    file listed exists with the listed size and SHA-256; arrays have the manifest dtypes and
    shapes; float arrays are finite; ids are in range; strings are complete and categories
    known; each record's split agrees with the split rule; train and test share no garment
    id; counts, garment-id lists and config hash in the manifest agree with the shards;
    no stray shard directories.
    """
    root = os.fspath(root)
    path = os.path.join(root, "manifest.json")
    try:
        with open(path, "rb") as f:
            manifest = json.loads(f.read())
    except FileNotFoundError:
        return [f"{root}: manifest.json missing (generation not finalized?)"]
    except (OSError, ValueError) as e:
        return [f"{path}: unreadable ({e})"]
    problems: list[str] = []
    if manifest.get("format") != fmt.FORMAT_NAME or manifest.get("version") != fmt.FORMAT_VERSION:
        return [f"{path}: format {manifest.get('format')!r} v{manifest.get('version')!r}, "
                f"expected {fmt.FORMAT_NAME!r} v{fmt.FORMAT_VERSION}"]
    try:
        rule = fmt.SplitRule.from_json(manifest["split"])
        dims = {k: int(manifest["dims"][k]) for k in ("F", "N", "K", "P")}
        if "V" in manifest["dims"]:
            dims["V"] = int(manifest["dims"]["V"])
        shards = list(manifest["shards"])
        config = manifest["config"]
    except (KeyError, TypeError, ValueError) as e:
        return [f"{path}: incomplete manifest ({e!r})"]
    config_sha = fmt.config_hash(config, rule)
    if manifest.get("config_sha256") != config_sha:
        problems.append("manifest: config_sha256 does not match its config and split rule")
    if manifest.get("seed") != config.get("seed"):
        problems.append("manifest: seed differs from config['seed']")
    cfg_path = os.path.join(root, "config.json")
    try:
        with open(cfg_path, "rb") as f:
            if json.loads(f.read()).get("config_sha256") != config_sha:
                problems.append("config.json: config_sha256 differs from the manifest")
    except (OSError, ValueError):
        problems.append("config.json missing or unreadable")
    if [s.get("index") for s in shards] != list(range(len(shards))):
        problems.append("manifest: shard indices are not 0..n-1 in order")

    splits: list[str] = []
    gids: list[int] = []
    cats: list[str] = []
    for info in shards:
        p, seen = _validate_shard(root, info, dims, rule, config_sha)
        problems += p
        splits += seen["split"]
        gids += seen["garment_id"]
        cats += seen["category"]
    listed = {os.path.basename(str(s.get("path", ""))) for s in shards}
    sdir = os.path.join(root, "shards")
    if os.path.isdir(sdir):
        stray = sorted(set(os.listdir(sdir)) - listed)
        if stray:
            problems.append(f"shards/: entries not in the manifest: {stray[:10]}")
    if len(splits) == len(gids) == sum(int(s.get("num_records", 0)) for s in shards):
        train = {g for g, s in zip(gids, splits) if s == "train"}
        test = {g for g, s in zip(gids, splits) if s == "test"}
        both = sorted(train & test)
        if both:
            problems.append(f"split: garment ids in both train and test: {both[:10]}")
        counts = {s: splits.count(s) for s in fmt.SPLITS}
        if manifest.get("num_records_per_split") != counts:
            problems.append(f"manifest: num_records_per_split {manifest.get('num_records_per_split')} != shards {counts}")
        if manifest.get("num_records") != len(splits):
            problems.append(f"manifest: num_records {manifest.get('num_records')} != shards {len(splits)}")
        if manifest.get("garment_ids") != {"train": sorted(train), "test": sorted(test)}:
            problems.append("manifest: garment_ids per split disagree with the shards")
        per_cat: dict[str, int] = {}
        for c in cats:
            per_cat[c] = per_cat.get(c, 0) + 1
        if manifest.get("num_records_per_category") != dict(sorted(per_cat.items())):
            problems.append("manifest: num_records_per_category disagrees with the shards")
    return problems
