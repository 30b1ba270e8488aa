import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gmd.schema import (
    GRASPS_SCHEMA,
    METRIC_NAMES,
    OBJECTS_SCHEMA,
    SCHEMA_VERSION,
    grasp_corners,
    open_dataset,
    project_grasps,
    wrap_angle,
)
from gmd.schema.writer import (
    commit_shard,
    create_dataset,
    new_temp_shard,
    read_manifest,
    remove_stale_temps,
    write_shard_files,
)


def _tables(n_images=2, n_grasps=3, rng=None):
    rng = rng or np.random.default_rng(0)
    n = n_images * n_grasps
    columns = {}
    for field in GRASPS_SCHEMA:
        if field.name == "image_id":
            values = pa.array(np.repeat(np.arange(n_images), n_grasps), field.type)
        elif field.name == "object_id":
            values = pa.array(["obj-a"] * n)
        elif field.name == "scene_id":
            values = pa.nulls(n, field.type)
        elif field.name == "stage":
            values = pa.array(["provisional"] * n).dictionary_encode().cast(field.type)
        elif field.name == "label":
            values = pa.array(rng.integers(0, 2, n), field.type)
        elif field.name in ("candidate_id", "noisy_trials"):
            values = pa.array(np.arange(n), field.type)
        elif field.name in METRIC_NAMES and field.name != "grasp_width":
            values = pa.nulls(n, field.type)
        else:
            values = pa.array(rng.normal(size=n), field.type)
        columns[field.name] = values
    grasps = pa.Table.from_pydict(columns, schema=GRASPS_SCHEMA)
    objects = pa.Table.from_pylist(
        [{"object_id": "obj-a", "source": "a.obj", "status": "ok", "mass": 0.1}],
        schema=OBJECTS_SCHEMA,
    )
    return grasps, objects


def _write(root, shard_id, n_images=2):
    rng = np.random.default_rng(1)
    grasps, objects = _tables(n_images)
    depth = rng.uniform(0.4, 0.6, (n_images, 32, 48)).astype(np.float32)
    intrinsics = np.repeat(np.eye(3)[None], n_images, axis=0)
    extrinsics = np.repeat(np.eye(4)[None], n_images, axis=0)
    temp = new_temp_shard(root, shard_id)
    write_shard_files(
        temp, depth, intrinsics, extrinsics, np.zeros(n_images, np.int32), grasps, objects
    )
    counts = {"objects": 1, "images": n_images, "grasps": len(grasps), "positives": 0}
    return temp, counts, depth, grasps


def test_shard_round_trips_with_declared_schema(tmp_path):
    create_dataset(tmp_path, job={"a": 1}, gripper={"g": 1}, evaluator={"id": "provisional"})
    temp, counts, depth, grasps = _write(tmp_path, "shard-00000")
    assert commit_shard(tmp_path, "shard-00000", temp, counts)
    ds = open_dataset(str(tmp_path))
    assert ds.shard_ids == ["shard-00000"]
    assert len(ds) == 2
    records = list(ds.iter_images())
    assert [r.image_id for r in records] == [0, 1]
    np.testing.assert_array_equal(records[1].depth, depth[1])
    assert records[0].object_id == "obj-a"
    assert records[0].grasps.num_rows == 3
    assert records[0].grasps.column("image_id").to_pylist() == [0, 0, 0]
    # The file's schema is the declared one, with its version, and nulls stay nulls.
    schema = pq.read_schema(tmp_path / "shards" / "shard-00000" / "grasps.parquet")
    assert schema.metadata[b"schema_version"] == SCHEMA_VERSION.encode()
    assert schema.remove_metadata().equals(GRASPS_SCHEMA.remove_metadata())
    assert ds.grasps().column("epsilon_quality").null_count == 6
    assert ds.grasps().column("grasp_width").to_pylist() == pytest.approx(
        grasps.column("grasp_width").to_pylist()
    )
    # The manifest records checksums of what it committed.
    entry = read_manifest(tmp_path)["shards"]["shard-00000"]
    assert set(entry["sha256"]) == {"images.zarr", "grasps.parquet", "objects.parquet"}


def test_a_shard_is_committed_once_even_if_written_twice(tmp_path):
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    first, counts, *_ = _write(tmp_path, "shard-00000")
    second, *_ = _write(tmp_path, "shard-00000")
    assert commit_shard(tmp_path, "shard-00000", first, counts)
    assert not commit_shard(tmp_path, "shard-00000", second, counts)
    assert not second.exists()
    assert len(open_dataset(str(tmp_path))) == 2


def test_uncommitted_and_orphaned_shards_are_invisible(tmp_path):
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    temp, counts, *_ = _write(tmp_path, "shard-00001")
    # A directory under a final name without a manifest entry: a crash after the rename.
    orphan, *_ = _write(tmp_path, "shard-00002")
    orphan.rename(tmp_path / "shards" / "shard-00002")
    ds = open_dataset(str(tmp_path))
    assert ds.shard_ids == [] and len(ds) == 0 and list(ds.iter_images()) == []
    with pytest.raises(KeyError):
        ds.grasps("shard-00002")
    # Committing over the orphan replaces it.
    replacement, counts, *_ = _write(tmp_path, "shard-00002", n_images=3)
    assert commit_shard(tmp_path, "shard-00002", replacement, {**counts})
    assert len(open_dataset(str(tmp_path))) == 3
    assert remove_stale_temps(tmp_path) == 1 and not temp.exists()


def test_killed_write_leaves_no_visible_shard(tmp_path):
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    script = textwrap.dedent(
        f"""
        import os, signal, numpy as np
        from gmd.schema.writer import new_temp_shard, write_shard_files
        from tests.test_schema import _tables
        grasps, objects = _tables()
        temp = new_temp_shard({str(tmp_path)!r}, "shard-00000")
        depth = np.zeros((2, 32, 48), np.float32)
        write_shard_files(temp, depth, np.zeros((2, 3, 3)), np.zeros((2, 4, 4)),
                          np.zeros(2, np.int32), grasps, objects)
        os.kill(os.getpid(), signal.SIGKILL)  # dies after writing, before committing
        """
    )
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", script], cwd=repo, timeout=120)
    assert done.returncode == -9
    leftovers = list((tmp_path / "shards").iterdir())
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".tmp-")
    ds = open_dataset(str(tmp_path))
    assert ds.shard_ids == [] and len(ds) == 0
    assert json.loads((tmp_path / "manifest.json").read_text())["shards"] == {}


def test_dataset_of_a_different_job_is_not_mixed(tmp_path):
    job = {"params": {"seed": 0, "views": 2}, "objects": ["a"], "shard_plan": "tapered-16"}
    create_dataset(tmp_path, job=job, gripper={}, evaluator={})
    create_dataset(tmp_path, job=job, gripper={}, evaluator={})
    with pytest.raises(FileExistsError, match="different job"):
        create_dataset(tmp_path, job={**job, "objects": ["b"]}, gripper={}, evaluator={})
    # The message names what differs: a parameter, the shard plan (an older release's
    # dataset has none), the gripper.
    older = {"params": {"seed": 1, "views": 2}, "objects": ["a"]}
    with pytest.raises(FileExistsError, match=r"its params\.seed, shard_plan, gripper differ"):
        create_dataset(tmp_path, job=older, gripper={"width": 1}, evaluator={})


def test_open_dataset_refuses_what_is_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        open_dataset(str(tmp_path))


def test_wrap_angle_range_and_axis_symmetry():
    angles = np.linspace(-10, 10, 1001)
    wrapped = wrap_angle(angles)
    assert np.all(wrapped >= -np.pi / 2) and np.all(wrapped < np.pi / 2)
    assert np.allclose(np.sin(2 * wrapped), np.sin(2 * angles))
    assert wrap_angle(np.array([np.pi / 2]))[0] == pytest.approx(-np.pi / 2)


def test_projection_of_a_grasp_seen_from_straight_above():
    # Camera 0.5 m above the origin looking down, image x along world x, image y along -y.
    E = np.eye(4)
    E[:3, :3] = np.diag([1.0, -1.0, -1.0])
    E[:3, 3] = [0.0, 0.0, 0.5]
    K = np.array([[500.0, 0, 300], [0, 500.0, 300], [0, 0, 1]])
    out = project_grasps(
        np.array([[0.1, 0.0, 0.0]]), np.array([np.pi / 6]), np.array([0.08]), 0.02, K, E
    )
    assert out["u"][0] == pytest.approx(400.0) and out["v"][0] == pytest.approx(300.0)
    # World +y is image -v, so a grasp at +30 degrees in the world is at -30 in the image.
    assert out["angle"][0] == pytest.approx(-np.pi / 6)
    assert out["width_px"][0] == pytest.approx(80.0) and out["jaw_px"][0] == pytest.approx(20.0)
    assert out["depth"][0] == pytest.approx(0.5)
    corners = grasp_corners(out["u"], out["v"], out["angle"], out["width_px"], out["jaw_px"])
    sides = np.linalg.norm(np.diff(corners[0], axis=0, append=corners[0][:1]), axis=1)
    assert sides == pytest.approx([80, 20, 80, 20])


def _scene_grasp_columns(object_ids: list[str], views: int) -> dict[str, np.ndarray]:
    """In-memory grasp columns (as the pipeline makes them): one grasp per object per view."""
    n = len(object_ids) * views
    columns = {}
    for field in GRASPS_SCHEMA:
        if field.name == "scene_id":
            continue
        if field.name == "image_id":
            columns[field.name] = np.repeat(np.arange(views), len(object_ids))
        elif field.name == "object_id":
            columns[field.name] = np.array(object_ids * views, object)
        elif field.name == "stage":
            columns[field.name] = np.array(["provisional"] * n)
        else:
            columns[field.name] = np.ones(n)
    return columns


def test_a_scene_shard_round_trips_with_its_masks_and_objects(tmp_path):
    from gmd.schema.shards import ShardBuilder
    from gmd.schema.tables import ObjectRecord

    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    shard = ShardBuilder("shard-00000", str(tmp_path), 8, 8)
    scenes = {"scene-000000": ["a", "b", "c"], "scene-000001": ["b", "d"]}
    masks = {}
    for scene, ids in scenes.items():
        pose = np.eye(4).ravel().tolist()
        records = [ObjectRecord(i, f"{i}.obj", scene, pose, True) for i in ids]
        mask = np.zeros((2, 8, 8), np.uint8)
        for j in range(len(ids)):
            mask[:, j, :] = j + 1  # row j shows object j
        masks[scene] = mask
        depth = np.full((2, 8, 8), 0.5, np.float32)
        cameras = np.repeat(np.eye(3)[None], 2, 0), np.repeat(np.eye(4)[None], 2, 0)
        shard.add_scene(records, depth, mask, *cameras, _scene_grasp_columns(ids, 2))
    summary = shard.finish()
    assert commit_shard(tmp_path, "shard-00000", summary.temp_dir, summary.counts.to_dict())
    ds = open_dataset(str(tmp_path))
    records = list(ds.iter_images())
    assert [r.scene_id for r in records] == ["scene-000000"] * 2 + ["scene-000001"] * 2
    assert records[0].scene_objects == ("a", "b", "c") and records[3].scene_objects == ("b", "d")
    np.testing.assert_array_equal(records[2].instance, masks["scene-000001"][0])
    # Every object's grasps are in each of its scene's views, named by object and scene.
    assert records[2].grasps.column("object_id").to_pylist() == ["b", "d"]
    assert set(records[2].grasps.column("scene_id").to_pylist()) == {"scene-000001"}
    objects = ds.objects()
    assert objects.column("scene_id").to_pylist() == ["scene-000000"] * 3 + ["scene-000001"] * 2
    assert objects.column("scene_resting").to_pylist() == [True] * 5
    # A shard holds scenes or single objects, never both.
    mixed = ShardBuilder("shard-00001", str(tmp_path), 8, 8)
    mixed.add_scene(
        [ObjectRecord("a", "a.obj", "scene-000002")],
        np.zeros((1, 8, 8), np.float32),
        np.zeros((1, 8, 8), np.uint8),
        np.eye(3)[None],
        np.eye(4)[None],
        _scene_grasp_columns(["a"], 1),
    )
    with pytest.raises(ValueError, match="scenes .* or single objects"):
        mixed.writer.add_images(
            np.zeros((1, 8, 8), np.float32), np.eye(3)[None], np.eye(4)[None], np.zeros(1)
        )


def test_a_dataset_of_the_last_minor_version_reads_with_null_scenes(tmp_path):
    """2.2 files lack the scene columns: they read as single objects."""
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    temp, counts, *_ = _write(tmp_path, "shard-00000")
    for name in ("grasps.parquet", "objects.parquet"):
        table = pq.read_table(temp / name)
        older = table.drop_columns([c for c in table.column_names if "scene" in c])
        pq.write_table(older, temp / name)
    assert commit_shard(tmp_path, "shard-00000", temp, counts)
    record = next(open_dataset(str(tmp_path)).iter_images())
    assert record.scene_id is None and record.scene_objects == () and record.instance is None
    assert record.grasps.column("scene_id").null_count == record.grasps.num_rows
