"""The on-disk format of an mfjax trajectory dataset: fields, dims, split rule, checksums.

One record is one fold-stage trajectory. Per record (F = num_frames = 21, N = num_points
= 2048, K = max grasped vertices per gripper, P = garment parameter count; G = 2 grippers):

  trajectory        float32 [F, N, 3]  metres, z up; frame 0 = the state before the stage;
                                       the same mesh vertex ids in every frame.
  vertex_ids        int32   [N]        mesh vertex id of each point (>= 0).
  grasp_vertex_ids  int32   [G, K]     mesh vertex ids each gripper holds, padded with -1.
  grasp_paths       float32 [G, F, 3]  gripper position at each frame (0 when inactive).
  grasp_active      bool    [G]        whether the gripper is used in this stage.
  garment_id        int32   []         the garment the stage belongs to.
  stage             int32   []         stage index within the garment's fold (0, 1, 2).
  success           bool    []         the oracle's success after this stage.
  params            float32 [P]        garment parameters (padded by the generator).
  category          str                one of `CATEGORIES`.
  task_id           str                e.g. "short-sleeve/left".
  text              str                the instruction.
  split             str                "train" or "test" (assigned by the `SplitRule`).

Optional full-resolution fields (a dataset has both or neither; V = vertex capacity):

  full_trajectory   float32 [F, V, 3]  every mesh vertex at each frame (vertex id = row),
                                       rows >= num_vertices are 0.
  num_vertices      int32   []         the garment's vertex count (<= V).

Layout of a dataset root::

  root/config.json               the generation config (JSON, sorted keys) and split rule.
  root/shards/00000/<field>.npy  one raw `.npy` per array field, records stacked on axis 0
                                 (memory-mappable with `np.load(mmap_mode="r")`).
  root/shards/00000/strings.json the string fields, one list per field.
  root/shards/00000/shard.json   count, config hash, and per-file shape/dtype/size/SHA-256.
  root/manifest.json             written last: every shard with its files and checksums, the
                                 config and seed, dims, split rule, counts and garment ids
                                 per split.

Every file is deterministic for a given input (sorted JSON keys, no timestamps), so the same
seed gives byte-identical datasets.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import numpy as np

from mfjax.garments.garment import CATEGORIES

FORMAT_NAME = "mfjax-trajectories"
FORMAT_VERSION = 1
NUM_GRIPPERS = 2
SPLITS = ("train", "test")

# name -> (dtype, per-record shape with symbolic dims).
ARRAY_FIELDS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "trajectory": ("float32", ("F", "N", 3)),
    "vertex_ids": ("int32", ("N",)),
    "grasp_vertex_ids": ("int32", (NUM_GRIPPERS, "K")),
    "grasp_paths": ("float32", (NUM_GRIPPERS, "F", 3)),
    "grasp_active": ("bool", (NUM_GRIPPERS,)),
    "garment_id": ("int32", ()),
    "stage": ("int32", ()),
    "success": ("bool", ()),
    "params": ("float32", ("P",)),
}
# Optional: the full-resolution vertices per frame, padded to a capacity V (`has_full_res`).
FULL_RES_FIELDS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "full_trajectory": ("float32", ("F", "V", 3)),
    "num_vertices": ("int32", ()),
}
STRING_FIELDS = ("category", "task_id", "text", "split")
# Fields the caller supplies (split is assigned by the writer from the garment id).
INPUT_STRING_FIELDS = ("category", "task_id", "text")
SHARD_FILES = tuple(f"{k}.npy" for k in ARRAY_FIELDS) + ("strings.json",)  # listed in shard.json
FLOAT_FIELDS = tuple(k for k, (d, _) in {**ARRAY_FIELDS, **FULL_RES_FIELDS}.items()
                     if d.startswith("float"))


def has_full_res(dims: dict[str, int]) -> bool:
    """Whether a dataset with these dims holds the full-resolution fields (dim "V")."""
    return "V" in dims


def array_fields(dims: dict[str, int]) -> dict[str, tuple[str, tuple[str | int, ...]]]:
    """The array fields of a dataset with `dims`: `ARRAY_FIELDS`, and `FULL_RES_FIELDS`
    when it has the vertex capacity dim "V"."""
    return {**ARRAY_FIELDS, **FULL_RES_FIELDS} if has_full_res(dims) else dict(ARRAY_FIELDS)


def shard_files(dims: dict[str, int]) -> tuple[str, ...]:
    """The files listed in a shard.json of a dataset with `dims`."""
    return tuple(f"{k}.npy" for k in array_fields(dims)) + ("strings.json",)


@dataclasses.dataclass(frozen=True)
class SplitRule:
    """Whole garments are held out: `garment_id % modulus == test_remainder` -> "test".

    MetaFold's rule is modulus 5, remainder 0 (every fifth garment is a test garment).
    """

    modulus: int = 5
    test_remainder: int = 0

    def __post_init__(self):
        if int(self.modulus) < 1:
            raise ValueError(f"SplitRule.modulus must be >= 1, got {self.modulus}")
        if not 0 <= int(self.test_remainder) < int(self.modulus):
            raise ValueError(
                f"SplitRule.test_remainder must be in [0, {self.modulus}), got {self.test_remainder}")

    def of(self, garment_id: int) -> str:
        return "test" if int(garment_id) % int(self.modulus) == int(self.test_remainder) else "train"

    def to_json(self) -> dict[str, int]:
        return {"modulus": int(self.modulus), "test_remainder": int(self.test_remainder)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "SplitRule":
        return cls(modulus=int(d["modulus"]), test_remainder=int(d["test_remainder"]))


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, fixed separators, UTF-8, trailing newline)."""
    return (json.dumps(obj, sort_keys=True, indent=1, ensure_ascii=False,
                       allow_nan=False) + "\n").encode("utf-8")


def config_hash(config: dict[str, Any], split_rule: SplitRule) -> str:
    """SHA-256 of the config and split rule: the identity a resumed writer must match."""
    return hashlib.sha256(canonical_json({"config": config, "split": split_rule.to_json()})).hexdigest()


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def write_bytes_atomic(path: str, data: bytes) -> None:
    """Write to `path` through a temporary name and rename (atomic on POSIX)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def resolve_shape(shape: tuple[str | int, ...], dims: dict[str, int]) -> tuple[int, ...]:
    return tuple(int(dims[s]) if isinstance(s, str) else int(s) for s in shape)


def infer_dims(record: dict[str, Any]) -> dict[str, int]:
    """The dims F, N, K, P (and V with the full-resolution fields) of one record (raises
    ValueError on a malformed record)."""
    try:
        traj = np.asarray(record["trajectory"])
        gids = np.asarray(record["grasp_vertex_ids"])
        params = np.asarray(record["params"])
    except KeyError as e:
        raise ValueError(f"record is missing field {e.args[0]!r}") from None
    if traj.ndim != 3 or traj.shape[2] != 3:
        raise ValueError(f"trajectory must be [F, N, 3], got shape {traj.shape}")
    if gids.ndim != 2 or gids.shape[0] != NUM_GRIPPERS:
        raise ValueError(f"grasp_vertex_ids must be [{NUM_GRIPPERS}, K], got shape {gids.shape}")
    if params.ndim != 1:
        raise ValueError(f"params must be [P], got shape {params.shape}")
    dims = {"F": int(traj.shape[0]), "N": int(traj.shape[1]), "K": int(gids.shape[1]),
            "P": int(params.shape[0])}
    present = [k for k in FULL_RES_FIELDS if k in record]
    if present and len(present) != len(FULL_RES_FIELDS):
        raise ValueError(f"record has {present} but not all of the full-resolution fields "
                         f"{list(FULL_RES_FIELDS)}")
    if present:
        full = np.asarray(record["full_trajectory"])
        if full.ndim != 3 or full.shape[2] != 3:
            raise ValueError(f"full_trajectory must be [F, V, 3], got shape {full.shape}")
        dims["V"] = int(full.shape[1])
    return dims


def stage_record(*, trajectory, vertex_ids, grasp_vertex_ids, grasp_paths, grasp_active,
                 num_vertices: int, garment_id: int, stage: int, success: bool, params,
                 category: str, task_id: str, text: str) -> dict[str, Any]:
    """One record of a folded stage, from a folding program's outputs for one garment.

    Args:
      trajectory: [F, N, 3] the observed points' positions.
      vertex_ids: [N] their mesh vertex ids.
      grasp_vertex_ids: [G, K] the ids each gripper holds; ids outside [0, num_vertices)
        (the program's padding) become -1.
      grasp_paths: [G, F, 3]; an inactive gripper's path becomes 0.
      grasp_active: [G] bool.
      params: [P] the garment's parameter vector.
    Returns the record's fields (cast to the format's dtypes; `check_record` validates).
    """
    gids = np.asarray(grasp_vertex_ids)
    active = np.asarray(grasp_active, bool)
    return {
        "trajectory": np.asarray(trajectory, np.float32),
        "vertex_ids": np.asarray(vertex_ids, np.int32),
        "grasp_vertex_ids": np.where((gids >= 0) & (gids < num_vertices), gids, -1).astype(np.int32),
        "grasp_paths": np.where(active[:, None, None], grasp_paths, 0.0).astype(np.float32),
        "grasp_active": active,
        "garment_id": np.int32(garment_id),
        "stage": np.int32(stage),
        "success": np.bool_(success),
        "params": np.asarray(params, np.float32),
        "category": category,
        "task_id": task_id,
        "text": text,
    }


def check_record(record: dict[str, Any], dims: dict[str, int], where: str = "record") -> dict[str, Any]:
    """Validate one input record against `dims`; return it with arrays cast to the format dtypes.

    Raises ValueError naming the field and the problem (missing, shape, dtype, non-finite,
    bad id, unknown category).
    """
    out: dict[str, Any] = {}
    fields = array_fields(dims)
    extra = [k for k in FULL_RES_FIELDS if k in record and k not in fields]
    if extra:
        raise ValueError(f"{where}: has {extra} but the dataset has no full-resolution fields")
    for name, (dtype, shape) in fields.items():
        if name not in record:
            raise ValueError(f"{where}: missing field {name!r}")
        raw = np.asarray(record[name])
        want = resolve_shape(shape, dims)
        if raw.shape != want:
            raise ValueError(f"{where}: field {name!r} has shape {raw.shape}, expected {want}")
        if dtype == "bool":
            if raw.dtype != np.bool_:
                raise ValueError(f"{where}: field {name!r} must be bool, got {raw.dtype}")
        elif dtype.startswith("int"):
            if not np.issubdtype(raw.dtype, np.integer):
                raise ValueError(f"{where}: field {name!r} must be an integer array, got {raw.dtype}")
            if raw.size and (raw.min() < np.iinfo(np.int32).min or raw.max() > np.iinfo(np.int32).max):
                raise ValueError(f"{where}: field {name!r} overflows int32")
        else:
            if not np.issubdtype(raw.dtype, np.floating):
                raise ValueError(f"{where}: field {name!r} must be a float array, got {raw.dtype}")
            if not np.all(np.isfinite(raw)):
                raise ValueError(f"{where}: field {name!r} has non-finite values (NaN/inf)")
        out[name] = raw.astype(dtype, copy=False)
    if np.any(out["vertex_ids"] < 0):
        raise ValueError(f"{where}: vertex_ids must be >= 0")
    if np.any(out["grasp_vertex_ids"] < -1):
        raise ValueError(f"{where}: grasp_vertex_ids must be >= 0 or -1 (padding)")
    if int(out["stage"]) < 0:
        raise ValueError(f"{where}: stage must be >= 0, got {int(out['stage'])}")
    if "num_vertices" in out:
        nv = int(out["num_vertices"])
        if not 0 < nv <= dims["V"]:
            raise ValueError(f"{where}: num_vertices {nv} not in [1, V = {dims['V']}]")
        if np.any(out["full_trajectory"][:, nv:] != 0.0):
            raise ValueError(f"{where}: full_trajectory rows >= num_vertices ({nv}) must be 0")
        if np.any(out["vertex_ids"] >= nv) or np.any(out["grasp_vertex_ids"] >= nv):
            raise ValueError(f"{where}: vertex ids >= num_vertices ({nv})")
    for name in INPUT_STRING_FIELDS:
        if name not in record:
            raise ValueError(f"{where}: missing field {name!r}")
        if not isinstance(record[name], (str, np.str_)):
            raise ValueError(f"{where}: field {name!r} must be a str, got {type(record[name]).__name__}")
        out[name] = str(record[name])
    if out["category"] not in CATEGORIES:
        raise ValueError(f"{where}: unknown category {out['category']!r}; expected one of {CATEGORIES}")
    return out
