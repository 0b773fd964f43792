"""The dataset format: round trip, corruption, resume, determinism, split, batches, interop."""

import os
import shutil

import numpy as np
import pytest

from mfjax.dataset import (ShardWriter, SplitRule, TrajectoryDataset, export_metafold_h5,
                           import_metafold_raw, read_metafold_h5, synthetic_records,
                           validate_dataset, write_dataset)
from mfjax.dataset import format as fmt
from mfjax.dataset import synthetic

N_POINTS = 96
CONFIG = {"seed": 3, "kind": "synthetic-test", "records_per_shard": 4}


def _records(n=18, seed=3):
    return synthetic_records(n, seed, num_points=N_POINTS)


def _tree_bytes(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            out[os.path.relpath(p, root)] = open(p, "rb").read()
    return out


def _flip_byte(path, offset=-7):
    b = bytearray(open(path, "rb").read())
    b[offset] ^= 0x5A
    open(path, "wb").write(bytes(b))


@pytest.fixture(scope="module")
def records():
    return _records()


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory, records):
    root = str(tmp_path_factory.mktemp("ds") / "a")
    write_dataset(root, records, CONFIG, records_per_shard=4)
    return root


def test_round_trip(dataset_root, records):
    assert validate_dataset(dataset_root) == []
    ds = TrajectoryDataset(dataset_root, "all")
    assert len(ds) == len(records)
    rule = SplitRule()
    for i, r in enumerate(records):
        got = ds.get(i)
        for name, (dtype, _) in fmt.ARRAY_FIELDS.items():
            assert got[name].dtype == np.dtype(dtype), name
            np.testing.assert_array_equal(got[name], np.asarray(r[name]), err_msg=name)
        for name in ("category", "task_id", "text"):
            assert got[name] == r[name]
        assert got["split"] == rule.of(int(r["garment_id"]))
    batch = ds.get([3, 0, 17, 5])
    assert batch["trajectory"].shape == (4, 21, N_POINTS, 3)
    np.testing.assert_array_equal(batch["trajectory"][2], records[17]["trajectory"])
    assert list(batch["task_id"]) == [records[i]["task_id"] for i in (3, 0, 17, 5)]
    with pytest.raises(ValueError, match="out of range"):
        ds.get(len(records))
    man = ds.manifest
    assert man["seed"] == 3 and man["config"] == CONFIG
    assert man["num_records"] == len(records)
    assert man["dims"] == {"F": 21, "N": N_POINTS, "K": 8, "P": 8}


def test_several_roots_read_as_one_dataset(dataset_root, tmp_path, records):
    other_records = _records(n=7, seed=11)
    other = str(tmp_path / "b")
    write_dataset(other, other_records, dict(CONFIG, seed=11), records_per_shard=3)
    both = TrajectoryDataset([dataset_root, other], "all")
    assert len(both) == len(records) + len(other_records)
    assert both.roots == (dataset_root, other)
    want = np.stack([np.asarray(r["trajectory"]) for r in list(records) + other_records])
    np.testing.assert_array_equal(both.field("trajectory"), want)
    assert list(both.task_id) == [r["task_id"] for r in list(records) + other_records]
    # each root keeps its own split: the train split is the union of the two train splits
    tr = TrajectoryDataset([dataset_root, other], "train")
    assert len(tr) == len(TrajectoryDataset(dataset_root, "train")) + len(
        TrajectoryDataset(other, "train"))
    np.testing.assert_array_equal(tr.get([len(tr) - 1])["trajectory"][0],
                                  TrajectoryDataset(other, "train").get(-1)["trajectory"])
    with pytest.raises(ValueError, match="given twice"):
        TrajectoryDataset([dataset_root, os.path.join(dataset_root, ".")], "all")
    with pytest.raises(ValueError, match="no dataset root"):
        TrajectoryDataset([], "all")
    copy = str(tmp_path / "copy")
    shutil.copytree(dataset_root, copy)
    with pytest.raises(ValueError, match="same generation config"):
        TrajectoryDataset([dataset_root, copy], "all")
    other_copy = str(tmp_path / "other_copy")
    shutil.copytree(other, other_copy)
    with pytest.raises(ValueError, match="same generation config"):  # not only against root 0
        TrajectoryDataset([dataset_root, other, other_copy], "all")
    wide = str(tmp_path / "wide")
    write_dataset(wide, synthetic_records(4, 5, num_points=2 * N_POINTS),
                  dict(CONFIG, seed=5), records_per_shard=4)
    with pytest.raises(ValueError, match="differ in their dims"):
        TrajectoryDataset([dataset_root, wide], "all")


def test_split_disjoint_and_configurable(dataset_root, tmp_path, records):
    tr, te = TrajectoryDataset(dataset_root, "train"), TrajectoryDataset(dataset_root, "test")
    assert len(tr) + len(te) == len(records) and len(te) > 0 and len(tr) > 0
    gtr, gte = set(tr.field("garment_id").tolist()), set(te.field("garment_id").tolist())
    assert not gtr & gte
    assert all(g % 5 == 0 for g in gte) and all(g % 5 for g in gtr)
    root = str(tmp_path / "mod3")
    man = write_dataset(root, records, CONFIG, records_per_shard=6, split=SplitRule(3, 1))
    assert man["split"] == {"modulus": 3, "test_remainder": 1}
    assert all(g % 3 == 1 for g in man["garment_ids"]["test"])
    assert validate_dataset(root) == []


def test_corruption_is_reported(dataset_root, tmp_path):
    root = str(tmp_path / "c")
    shutil.copytree(dataset_root, root)
    _flip_byte(os.path.join(root, "shards", "00001", "trajectory.npy"))
    problems = validate_dataset(root)
    assert any("00001" in p and "trajectory.npy" in p and "checksum" in p for p in problems), problems
    _flip_byte(os.path.join(root, "shards", "00002", "strings.json"), offset=40)
    assert any("00002" in p and "strings.json" in p for p in validate_dataset(root))
    shutil.rmtree(os.path.join(root, "shards", "00003"))
    assert any("00003" in p and "missing" in p for p in validate_dataset(root))
    os.remove(os.path.join(root, "manifest.json"))
    assert validate_dataset(root) == [f"{root}: manifest.json missing (generation not finalized?)"]


def test_validate_catches_split_leak_and_bad_values(dataset_root, tmp_path):
    # A shard rewritten by hand with a non-finite value and a wrong split name, checksums
    # updated so that only the content checks can catch it.
    root = str(tmp_path / "leak")
    shutil.copytree(dataset_root, root)
    d = os.path.join(root, "shards", "00000")
    traj = np.load(os.path.join(d, "trajectory.npy"))
    traj[1, 3, 5, 2] = np.nan
    np.save(os.path.join(d, "trajectory.npy"), traj)
    import json
    strings = json.load(open(os.path.join(d, "strings.json")))
    strings["split"][1] = "train" if strings["split"][1] == "test" else "test"  # garment 1 has 3 records
    open(os.path.join(d, "strings.json"), "wb").write(fmt.canonical_json(strings))
    man = json.load(open(os.path.join(root, "manifest.json")))
    meta = json.load(open(os.path.join(d, "shard.json")))
    for name in ("trajectory.npy", "strings.json"):
        meta["files"][name]["sha256"] = fmt.sha256_file(os.path.join(d, name))
        meta["files"][name]["bytes"] = os.path.getsize(os.path.join(d, name))
    open(os.path.join(d, "shard.json"), "wb").write(fmt.canonical_json(meta))
    man["shards"][0]["files"] = meta["files"]
    man["shards"][0]["shard_json_sha256"] = fmt.sha256_file(os.path.join(d, "shard.json"))
    open(os.path.join(root, "manifest.json"), "wb").write(fmt.canonical_json(man))
    problems = validate_dataset(root)
    assert any("non-finite" in p and "records [1]" in p for p in problems), problems
    assert any("split rule" in p for p in problems), problems
    assert any("both train and test" in p for p in problems), problems
    assert any("num_records_per_split" in p for p in problems), problems


def test_writer_rejects_bad_records(tmp_path):
    recs = _records(2)
    bad = dict(recs[0], trajectory=recs[0]["trajectory"].copy())
    bad["trajectory"][0, 0, 0] = np.inf
    w = ShardWriter(str(tmp_path / "w"), CONFIG)
    with pytest.raises(ValueError, match="'trajectory' has non-finite"):
        w.write(0, [bad])
    with pytest.raises(ValueError, match="'vertex_ids' has shape"):
        w.write(0, [recs[0], dict(recs[1], vertex_ids=recs[1]["vertex_ids"][:-1])])
    with pytest.raises(ValueError, match="unknown category"):
        w.write(0, [dict(recs[0], category="skirt")])
    with pytest.raises(ValueError, match="missing field 'text'"):
        w.write(0, [{k: v for k, v in recs[0].items() if k != "text"}])
    with pytest.raises(ValueError, match="different config"):
        ShardWriter(str(tmp_path / "w"), dict(CONFIG, seed=4))


def test_resume_after_kill_is_byte_identical(dataset_root, tmp_path, records):
    root = str(tmp_path / "killed")
    w = ShardWriter(root, CONFIG)
    chunks = [records[i:i + 4] for i in range(0, len(records), 4)]
    w.write(0, chunks[0])
    w.write(1, chunks[1])
    w.write(2, chunks[2])
    _flip_byte(os.path.join(root, "shards", "00002", "grasp_paths.npy"))   # torn shard
    os.makedirs(os.path.join(root, "shards", ".tmp-00003-999"))           # killed mid-write
    open(os.path.join(root, "shards", ".tmp-00003-999", "trajectory.npy"), "wb").write(b"junk")
    w2 = ShardWriter(root, CONFIG)
    assert [w2.done(i) for i in range(len(chunks))] == [True, True, False, False, False]
    with pytest.raises(ValueError, match="missing or invalid"):
        w2.finalize(len(chunks))
    for i, c in enumerate(chunks):
        if not w2.done(i):
            w2.write(i, c)
    w2.finalize(len(chunks))
    assert _tree_bytes(root) == _tree_bytes(dataset_root)
    assert validate_dataset(root) == []


def test_same_seed_same_bytes(dataset_root, tmp_path):
    root = str(tmp_path / "again")
    write_dataset(root, _records(), CONFIG, records_per_shard=4)
    assert _tree_bytes(root) == _tree_bytes(dataset_root)
    other = str(tmp_path / "other")
    write_dataset(other, _records(seed=4), dict(CONFIG, seed=4), records_per_shard=4)
    a, b = _tree_bytes(other), _tree_bytes(dataset_root)
    assert a.keys() == b.keys() and a["shards/00000/trajectory.npy"] != b["shards/00000/trajectory.npy"]


def test_write_from_stacked_batch(dataset_root, tmp_path, records):
    root = str(tmp_path / "stacked")
    w = ShardWriter(root, CONFIG)
    chunks = [records[i:i + 4] for i in range(0, len(records), 4)]
    for i, c in enumerate(chunks):
        batch = {k: (np.stack([r[k] for r in c]) if k not in ("category", "task_id", "text")
                     else [r[k] for r in c]) for k in c[0]}
        w.write(i, batch)
    w.finalize(len(chunks))
    assert _tree_bytes(root) == _tree_bytes(dataset_root)


def test_batches_deterministic_and_sharded(dataset_root):
    ds = TrajectoryDataset(dataset_root, "train")
    n = len(ds)

    def ids(it):
        return [tuple(zip(b["garment_id"].tolist(), b["stage"].tolist(), b["task_id"].tolist()))
                for b in it]

    e0 = ids(ds.iterate_batches(2, seed=7, epoch=0))
    assert e0 == ids(ds.iterate_batches(2, seed=7, epoch=0))
    assert e0 != ids(ds.iterate_batches(2, seed=7, epoch=1))
    assert len(e0) == n // 2 and all(len(b) == 2 for b in e0)
    full = ids(ds.iterate_batches(4, seed=7, epoch=0, drop_last=False))
    flat = [r for b in full for r in b]
    assert len(flat) == n and len(set(flat)) == n
    # Two processes: disjoint halves of each global batch, together the single-process batch.
    p0 = ids(ds.iterate_batches(2, seed=7, epoch=0, process_index=0, process_count=2))
    p1 = ids(ds.iterate_batches(2, seed=7, epoch=0, process_index=1, process_count=2))
    single = ids(ds.iterate_batches(4, seed=7, epoch=0))
    assert len(p0) == len(p1) == len(single) == n // 4
    assert [a + b for a, b in zip(p0, p1)] == single
    assert ids(ds.iterate_batches(2, seed=7, epoch=0, start_batch=2)) == e0[2:]
    only = next(ds.iterate_batches(3, seed=1, epoch=0, fields=["trajectory"]))
    assert set(only) == {"trajectory"}


def test_metafold_h5_round_trip(dataset_root, tmp_path):
    paths = export_metafold_h5(dataset_root, str(tmp_path / "h5"), splits=("test",))
    ds = TrajectoryDataset(dataset_root, "test")
    assert len(paths) == len(ds)
    for i, p in enumerate(paths):
        h = read_metafold_h5(p)
        r = ds.get(i)
        assert h["points"].shape == (N_POINTS, 3) and h["trajectories"].shape == (N_POINTS, 21, 3)
        np.testing.assert_array_equal(h["points"], r["trajectory"][0])
        np.testing.assert_array_equal(h["trajectories"], r["trajectory"].transpose(1, 0, 2))
        assert h["description"] == r["text"]
        assert h["attrs"]["task_id"] == r["task_id"] and h["attrs"]["garment_id"] == r["garment_id"]


def test_import_metafold_raw(tmp_path):
    import trimesh

    # A 6x5 grid garment, y up (lying in the x-z plane at y = 0.3), scaled by 100 (cm), whose
    # right half lifts over 4 frames.
    gx, gz = np.meshgrid(np.linspace(-30, 30, 6), np.linspace(-20, 20, 5))
    base = np.stack([gx.ravel(), np.full(gx.size, 30.0), gz.ravel()], axis=1)
    faces = []
    for r in range(4):
        for c in range(5):
            a = r * 6 + c
            faces += [[a, a + 1, a + 7], [a, a + 7, a + 6]]
    root = tmp_path / "raw"
    for t, name in enumerate(["garment_a", "garment_b"]):
        d = root / name
        d.mkdir(parents=True)
        for k in range(4):
            v = base.copy()
            v[:, 1] += np.where(v[:, 0] > 0, 5.0 * k * (t + 1), 0.0)
            mesh = trimesh.Trimesh(v, np.asarray(faces), process=False)
            (d / f"frame_{k:02d}.obj").write_text(mesh.export(file_type="obj"))
        if t == 0:
            (d / "description.txt").write_text("Fold the no-sleeve cloth from the right.\n")
    recs = import_metafold_raw(str(root), "no-sleeve", num_points=20, seed=1, num_frames=7,
                               scale=0.01, garment_ids=[10, 11])
    assert len(recs) == 2
    r = recs[0]
    assert r["trajectory"].shape == (7, 20, 3) and r["vertex_ids"].shape == (20,)
    assert len(set(r["vertex_ids"].tolist())) == 20
    assert r["text"] == "Fold the no-sleeve cloth from the right."
    assert r["task_id"] == "no-sleeve/right" and recs[1]["task_id"] == "no-sleeve/unknown"
    # Expected: y-up -> z-up is (x, y, z) -> (x, -z, y); metres; centred; table at z = 0.
    ids = r["vertex_ids"]
    exp0 = np.stack([base[:, 0], -base[:, 2], base[:, 1] - 30.0], axis=1) * 0.01
    np.testing.assert_allclose(r["trajectory"][0], exp0[ids], atol=1e-6)
    # Frame 6 of 7 resampled from 4 frames = raw frame 3; frame 3 = raw frame 1.5.
    lift = np.where(base[ids, 0] > 0, 1.0, 0.0)
    np.testing.assert_allclose(r["trajectory"][6, :, 2], 0.15 * lift, atol=1e-6)
    np.testing.assert_allclose(r["trajectory"][3, :, 2], 0.075 * lift, atol=1e-6)
    root_ds = str(tmp_path / "imported")
    man = write_dataset(root_ds, recs, {"seed": 1, "source": "raw"})
    assert man["garment_ids"] == {"train": [11], "test": [10]}
    assert validate_dataset(root_ds) == []
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no trajectory folders"):
        import_metafold_raw(str(tmp_path / "empty"), "no-sleeve")
    with pytest.raises(ValueError, match="garment_ids has 1 entries for 2"):
        import_metafold_raw(str(root), "no-sleeve", garment_ids=[1])


def test_synthetic_records_are_rigid_folds():
    recs = synthetic_records(9, seed=0, num_points=400)
    assert [r["task_id"].split("/")[0] for r in recs[:4]] == ["no-sleeve"] + ["short-sleeve"] * 3
    for r in recs:
        cat, method = r["task_id"].split("/")
        assert r["text"] == synthetic.canonical_text(cat, method)
        tr = r["trajectory"].astype(np.float64)
        moved = np.linalg.norm(tr[-1] - tr[0], axis=1) > 1e-6
        assert 0 < moved.sum() < tr.shape[1]
        # Rigid: distances inside the moved part are kept in every frame.
        pm = tr[:, moved][:, :50]
        d0 = np.linalg.norm(pm[0, :, None] - pm[0, None], axis=-1)
        for k in (5, 10, 20):
            np.testing.assert_allclose(np.linalg.norm(pm[k, :, None] - pm[k, None], axis=-1), d0, atol=1e-5)
        # Lands flat, mirrored onto the rest: same height everywhere, a layer above the table.
        np.testing.assert_allclose(tr[-1, moved, 2], synthetic.TABLE_Z + 2 * synthetic.LAYER_GAP, atol=1e-6)
        shift = (tr[-1, moved, :2] - tr[0, moved, :2]).mean(axis=0)
        if method == "left":
            assert shift[0] > 0.02 and abs(shift[1]) < 1e-6
        elif method == "right":
            assert shift[0] < -0.02 and abs(shift[1]) < 1e-6
        else:
            assert shift[1] > 0.02 and abs(shift[0]) < 1e-6
        # Grippers: active where the fold is driven, their paths start at a held vertex
        # position and end mirrored across the line (z at the stacked height).
        act = r["grasp_active"]
        assert act.sum() == (1 if method in ("left", "right") and cat != "pants" else 2)
        for g in np.nonzero(act)[0]:
            held = r["grasp_vertex_ids"][g]
            assert (held >= 0).any() and np.all(held[held < 0] == -1)
            assert r["grasp_paths"][g, 0, 2] == pytest.approx(synthetic.TABLE_Z)
            assert r["grasp_paths"][g, -1, 2] == pytest.approx(synthetic.TABLE_Z + 2 * synthetic.LAYER_GAP)
            assert r["grasp_paths"][g, 10, 2] > 0.05   # lifted mid-arc
    assert synthetic_records(5, 1, num_points=64)[3]["trajectory"].tobytes() == \
        synthetic_records(5, 1, num_points=64)[3]["trajectory"].tobytes()


def _with_full_res(records, extra=7):
    """Records plus full-resolution fields: every vertex id < num_vertices gets a position,
    the sampled ids the trajectory's, the padding rows zeros."""
    nvs = [int(np.max(r["vertex_ids"])) + 1 + extra for r in records]
    cap = max(nvs) + 5
    out = []
    for r, nv in zip(records, nvs):
        traj = np.asarray(r["trajectory"])
        full = np.zeros((traj.shape[0], cap, 3), np.float32)
        full[:, :nv] = traj.mean(axis=1, keepdims=True) + 0.01 * np.arange(nv)[None, :, None]
        full[:, np.asarray(r["vertex_ids"])] = traj
        out.append({**r, "full_trajectory": full, "num_vertices": np.int32(nv)})
    return out, cap


def test_full_resolution_fields_round_trip_and_validate(tmp_path, records):
    full, cap = _with_full_res(records[:8])
    root = str(tmp_path / "full")
    man = write_dataset(root, full, CONFIG, records_per_shard=4)
    assert man["dims"]["V"] == cap and "full_trajectory" in man["fields"]
    assert validate_dataset(root) == []
    ds = TrajectoryDataset(root, "all")
    assert ds.has_full_res
    for i, r in enumerate(full):
        got = ds.get(i)
        np.testing.assert_array_equal(got["full_trajectory"], r["full_trajectory"])
        assert int(got["num_vertices"]) == int(r["num_vertices"])
        np.testing.assert_array_equal(got["full_trajectory"][:, got["vertex_ids"]], got["trajectory"])
    assert ds.get([0, 5], fields=["full_trajectory"])["full_trajectory"].shape == (2, 21, cap, 3)
    # A dataset without them says how to get them.
    plain = str(tmp_path / "plain")
    write_dataset(plain, records[:4], CONFIG, records_per_shard=4)
    assert not TrajectoryDataset(plain, "all").has_full_res
    with pytest.raises(ValueError, match="--full-res"):
        TrajectoryDataset(plain, "all").field("full_trajectory")
    # Writer checks: both fields or neither, zero padding, ids below the vertex count.
    bad = dict(full[0])
    del bad["num_vertices"]
    with pytest.raises(ValueError, match="full-resolution fields"):
        write_dataset(str(tmp_path / "b1"), [bad], CONFIG)
    bad = dict(full[0], full_trajectory=full[0]["full_trajectory"].copy())
    bad["full_trajectory"][:, -1] = 1.0
    with pytest.raises(ValueError, match="must be 0"):
        write_dataset(str(tmp_path / "b2"), [bad], CONFIG)
    bad = dict(full[0], num_vertices=np.int32(int(np.max(full[0]["vertex_ids"]))))
    with pytest.raises(ValueError, match="num_vertices"):
        write_dataset(str(tmp_path / "b3"), [bad], CONFIG)
    with pytest.raises(ValueError, match="no full-resolution"):
        write_dataset(str(tmp_path / "b4"), [records[0], full[1]], CONFIG)


def test_validate_catches_full_resolution_inconsistency(tmp_path, records):
    full, _ = _with_full_res(records[:4])
    root = str(tmp_path / "f")
    write_dataset(root, full, CONFIG, records_per_shard=4)
    shard = os.path.join(root, "shards", "00000")
    # Rewrite one file coherently (checksums updated), so only the content check can fail.
    path = os.path.join(shard, "full_trajectory.npy")
    arr = np.load(path)
    arr[2, 3, int(full[2]["vertex_ids"][0])] += 0.05
    np.save(path, arr)
    import json
    meta = json.loads(open(os.path.join(shard, "shard.json")).read())
    meta["files"]["full_trajectory.npy"]["sha256"] = fmt.sha256_file(path)
    open(os.path.join(shard, "shard.json"), "wb").write(fmt.canonical_json(meta))
    man = json.loads(open(os.path.join(root, "manifest.json")).read())
    man["shards"][0]["files"] = meta["files"]
    man["shards"][0]["shard_json_sha256"] = fmt.sha256_file(os.path.join(shard, "shard.json"))
    open(os.path.join(root, "manifest.json"), "wb").write(fmt.canonical_json(man))
    problems = validate_dataset(root)
    assert len(problems) == 1 and "differs from full_trajectory" in problems[0] and "[2]" in problems[0], problems


def test_stage_record_masks_padding_and_passes_the_format_check():
    """stage_record: grasp ids outside [0, V) become -1, an inactive gripper's path 0, and
    the record passes check_record with the dims it implies."""
    rng = np.random.default_rng(0)
    F, N, K, V = 3, 5, 4, 10
    gids = np.array([[0, 9, 10, -1], [3, 4, 5, 6]])
    paths = rng.normal(size=(2, F, 3))
    rec = fmt.stage_record(trajectory=rng.normal(size=(F, N, 3)), vertex_ids=np.arange(N),
                           grasp_vertex_ids=gids, grasp_paths=paths,
                           grasp_active=np.array([True, False]), num_vertices=V, garment_id=7,
                           stage=1, success=True, params=np.ones(3), category="pants",
                           task_id="pants/left", text="fold the left leg")
    np.testing.assert_array_equal(rec["grasp_vertex_ids"], [[0, 9, -1, -1], [3, 4, 5, 6]])
    np.testing.assert_array_equal(rec["grasp_paths"][0], paths[0].astype(np.float32))
    assert np.all(rec["grasp_paths"][1] == 0.0)
    dims = fmt.infer_dims(rec)
    assert (dims["F"], dims["N"], dims["K"]) == (F, N, K)
    out = fmt.check_record(rec, dims)
    assert out["garment_id"].dtype == np.int32 and out["trajectory"].dtype == np.float32
