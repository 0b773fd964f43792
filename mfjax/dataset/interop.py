"""Interoperability with MetaFold's data layouts.

* Processed layout (what MetaFold's trajectory model trains on): one H5 file per trajectory
  with `points` float32 [N, 3] (the first frame), `trajectories` float32 [N, F, 3] (point-
  major) and `description` (a string). `export_metafold_h5` writes it from a dataset root;
  extra attributes (task_id, category, garment_id, stage, success) ride along.
* Raw layout (what their simulator wrote): one folder per trajectory holding
  `frame_00.obj`, `frame_01.obj`, ... of the same mesh, optionally a text file with the
  instruction. `import_metafold_raw` turns such folders into records for `write_dataset`.
"""

from __future__ import annotations

import glob
import os
import re
from typing import Any, Sequence

import numpy as np

from mfjax.dataset import format as fmt
from mfjax.dataset.reader import TrajectoryDataset
from mfjax.garments.garment import CATEGORIES

DESCRIPTION_FILES = ("description.txt", "instruction.txt", "text.txt")


def export_metafold_h5(root: str, out_dir: str, splits: Sequence[str] = ("train", "test")) -> list[str]:
    """Write every record of `splits` as `out_dir/<split>/<index:06d>.h5`; return the paths."""
    import h5py

    paths = []
    for split in splits:
        ds = TrajectoryDataset(root, split)
        d = os.path.join(os.fspath(out_dir), split)
        os.makedirs(d, exist_ok=True)
        for i in range(len(ds)):
            r = ds.get(i)
            path = os.path.join(d, f"{i:06d}.h5")
            tmp = path + f".tmp-{os.getpid()}"
            with h5py.File(tmp, "w") as f:
                f.create_dataset("points", data=r["trajectory"][0])
                f.create_dataset("trajectories", data=np.ascontiguousarray(r["trajectory"].transpose(1, 0, 2)))
                f.create_dataset("description", data=r["text"], dtype=h5py.string_dtype("utf-8"))
                for k in ("task_id", "category"):
                    f.attrs[k] = r[k]
                for k in ("garment_id", "stage"):
                    f.attrs[k] = int(r[k])
                f.attrs["success"] = bool(r["success"])
            os.replace(tmp, path)
            paths.append(path)
    return paths


def read_metafold_h5(path: str) -> dict[str, Any]:
    """One MetaFold processed H5: `points` [N, 3], `trajectories` [N, F, 3], `description`, attrs."""
    import h5py

    with h5py.File(path, "r") as f:
        for k in ("points", "trajectories", "description"):
            if k not in f:
                raise ValueError(f"{path}: no {k!r} dataset (not MetaFold's processed layout)")
        out: dict[str, Any] = {"points": np.asarray(f["points"], np.float32),
                               "trajectories": np.asarray(f["trajectories"], np.float32)}
        desc = f["description"][()]
        out["description"] = desc.decode("utf-8") if isinstance(desc, bytes) else str(desc)
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    if out["points"].ndim != 2 or out["points"].shape[1] != 3:
        raise ValueError(f"{path}: points has shape {out['points'].shape}, expected [N, 3]")
    t = out["trajectories"]
    if t.ndim != 3 or t.shape[0] != out["points"].shape[0] or t.shape[2] != 3:
        raise ValueError(f"{path}: trajectories has shape {t.shape}, expected [N, F, 3]")
    return out


def read_obj_vertices(path: str) -> np.ndarray:
    """The `v x y z` lines of an OBJ file, in file order, as float64 [V, 3].

    Read directly rather than through a mesh loader, which may merge or reorder vertices:
    a trajectory needs the same vertex ids in every frame.
    """
    rows = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                parts = line.split()
                if len(parts) < 4:
                    raise ValueError(f"{path}: malformed vertex line {line.strip()!r}")
                rows.append(parts[1:4])
    if not rows:
        raise ValueError(f"{path}: no vertices")
    try:
        v = np.asarray(rows, dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: non-numeric vertex coordinates") from None
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: non-finite vertex coordinates")
    return v


def _frame_files(folder: str) -> list[str]:
    files = glob.glob(os.path.join(folder, "frame_*.obj"))
    keyed = []
    for p in files:
        m = re.fullmatch(r"frame_(\d+)\.obj", os.path.basename(p))
        if m:
            keyed.append((int(m.group(1)), p))
    return [p for _, p in sorted(keyed)]


def _to_z_up(frames: np.ndarray, up_axis: str) -> np.ndarray:
    """Rotate [T, V, 3] so the up axis becomes +z (right-handed rotations)."""
    if up_axis == "auto":
        up_axis = "xyz"[int(np.argmin(np.ptp(frames[0], axis=0)))]  # a flat garment's normal
    if up_axis == "z":
        return frames
    if up_axis == "y":   # rotation about x by +90 deg: (x, y, z) -> (x, -z, y)
        return np.stack([frames[..., 0], -frames[..., 2], frames[..., 1]], axis=-1)
    if up_axis == "x":   # rotation about y by -90 deg: (x, y, z) -> (-z, y, x)
        return np.stack([-frames[..., 2], frames[..., 1], frames[..., 0]], axis=-1)
    raise ValueError(f"up_axis must be 'auto', 'x', 'y' or 'z', got {up_axis!r}")


def _task_from_text(category: str, text: str) -> str:
    t = text.lower()
    if "left" in t:
        return f"{category}/left"
    if "right" in t:
        return f"{category}/right"
    if "bottom" in t or "up" in t:
        return f"{category}/bottom-up"
    return f"{category}/unknown"


def import_metafold_raw(folder: str, category: str, num_points: int = 2048, seed: int = 0,
                        num_frames: int = 21, up_axis: str = "auto", scale: float = 1.0,
                        garment_ids: Sequence[int] | None = None,
                        stages: Sequence[int] | None = None,
                        max_grasp: int = 8, num_params: int = 8) -> list[dict[str, Any]]:
    """Records from MetaFold's raw layout (one sub-folder of `frame_XX.obj` per trajectory).

    Args:
      folder: a folder of trajectory folders (sorted by name), or one trajectory folder.
      category: the garment category of all of them (one of `CATEGORIES`).
      num_points: points sampled from the mesh vertices, once per trajectory (without
        replacement when the mesh has enough vertices; sorted ids), seeded by (seed, i).
      num_frames: frames per record; a trajectory with another frame count is resampled by
        linear interpolation at evenly spaced frame positions (first and last kept).
      up_axis: "auto" (the axis of least extent in the first frame) or "x"/"y"/"z"; the
        frames are rotated so it becomes +z, multiplied by `scale`, centred in x, y on the
        first frame's centroid and shifted so the first frame's lowest point is at z = 0.
      garment_ids: per trajectory (default: its index), for the held-out split.
      stages: per trajectory stage index (default 0).

    The instruction comes from the first of `DESCRIPTION_FILES` present in the trajectory
    folder (else ""); the task id is read from it by keyword (left/right/bottom-up). The
    raw layout has no grasp ground truth: grasp ids are -1, paths 0, grippers inactive;
    `success` is True (the trajectories are demonstrations); params are 0.
    """
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if int(num_points) < 1 or int(num_frames) < 2:
        raise ValueError("need num_points >= 1 and num_frames >= 2")
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise ValueError(f"{folder}: not a directory")
    if _frame_files(folder):
        trajs = [folder]
    else:
        trajs = [os.path.join(folder, d) for d in sorted(os.listdir(folder))
                 if os.path.isdir(os.path.join(folder, d)) and _frame_files(os.path.join(folder, d))]
    if not trajs:
        raise ValueError(f"{folder}: no trajectory folders with frame_XX.obj files")
    if garment_ids is not None and len(garment_ids) != len(trajs):
        raise ValueError(f"garment_ids has {len(garment_ids)} entries for {len(trajs)} trajectories")
    if stages is not None and len(stages) != len(trajs):
        raise ValueError(f"stages has {len(stages)} entries for {len(trajs)} trajectories")
    records = []
    for i, tdir in enumerate(trajs):
        files = _frame_files(tdir)
        if len(files) < 2:
            raise ValueError(f"{tdir}: a trajectory needs at least 2 frames, found {len(files)}")
        frames = [read_obj_vertices(p) for p in files]
        nv = {f.shape[0] for f in frames}
        if len(nv) != 1:
            raise ValueError(f"{tdir}: frames have different vertex counts {sorted(nv)}")
        arr = _to_z_up(np.stack(frames), up_axis) * float(scale)
        if arr.shape[0] != int(num_frames):
            pos = np.linspace(0.0, arr.shape[0] - 1, int(num_frames))
            lo = np.floor(pos).astype(int)
            hi = np.minimum(lo + 1, arr.shape[0] - 1)
            w = (pos - lo)[:, None, None]
            arr = arr[lo] * (1 - w) + arr[hi] * w
        centre = arr[0].mean(axis=0)
        arr = arr - np.array([centre[0], centre[1], arr[0, :, 2].min()])
        V = arr.shape[1]
        rng = np.random.default_rng([int(seed), i])
        ids = np.sort(rng.choice(V, int(num_points), replace=V < int(num_points))).astype(np.int32)
        text = ""
        for name in DESCRIPTION_FILES:
            p = os.path.join(tdir, name)
            if os.path.isfile(p):
                text = open(p, encoding="utf-8").read().strip()
                break
        records.append({
            "trajectory": arr[:, ids].astype(np.float32),
            "vertex_ids": ids,
            "grasp_vertex_ids": np.full((fmt.NUM_GRIPPERS, int(max_grasp)), -1, np.int32),
            "grasp_paths": np.zeros((fmt.NUM_GRIPPERS, int(num_frames), 3), np.float32),
            "grasp_active": np.zeros(fmt.NUM_GRIPPERS, bool),
            "garment_id": np.int32(i if garment_ids is None else garment_ids[i]),
            "stage": np.int32(0 if stages is None else stages[i]),
            "success": np.bool_(True),
            "params": np.zeros(int(num_params), np.float32),
            "category": category,
            "task_id": _task_from_text(category, text),
            "text": text,
        })
    return records
