"""The one place tables of the format are built, and the one place an image meets its grasps."""

import numpy as np
import pyarrow as pa
import pytest

from gmd.schema import GRASPS_SCHEMA, METRIC_NAMES, open_dataset
from gmd.schema.tables import grasp_table, object_table
from gmd.schema.writer import commit_shard, create_dataset, new_temp_shard, write_shard_files


def _columns(n, rng):
    columns = {}
    for field in reversed(GRASPS_SCHEMA):  # any order in, schema order out
        if field.name == "stage":
            columns["stage"] = np.array(["coarse", "fine"] * (n // 2), object)
        elif field.name == "object_id":
            columns["object_id"] = np.array(["a"] * n, object)
        elif pa.types.is_integer(field.type):
            columns[field.name] = np.arange(n)
        else:
            columns[field.name] = rng.normal(size=n)
    return columns


def test_grasp_tables_follow_the_format_rules(rng):
    columns = _columns(6, rng)
    columns["epsilon_quality"][[1, 4]] = np.nan
    columns["p_xgb"][:] = np.nan
    table = grasp_table(columns)
    assert table.schema.equals(GRASPS_SCHEMA, check_metadata=True)
    assert table.column_names == GRASPS_SCHEMA.names
    # Not computed in memory is null on disk, for metrics and fine probabilities.
    assert table.column("epsilon_quality").null_count == 2
    assert table.column("p_xgb").null_count == 6
    assert table.column("grasp_width").null_count == 0
    assert pa.types.is_dictionary(table.schema.field("stage").type)
    assert table.column("stage").to_pylist() == ["coarse", "fine"] * 3
    del columns["label"]
    with pytest.raises(ValueError, match="lack the columns label"):
        grasp_table(columns)


def test_the_writer_refuses_a_table_outside_the_schema(tmp_path, rng):
    grasps = grasp_table(_columns(4, rng))
    objects = object_table([{"object_id": "a", "source": "a.obj", "status": "ok"}])
    inferred = pa.Table.from_pydict({name: grasps.column(name) for name in grasps.column_names})
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    shard = new_temp_shard(tmp_path, "s")
    depth = np.zeros((1, 4, 4), np.float32)
    args = (np.tile(np.eye(3), (1, 1, 1)), np.tile(np.eye(4), (1, 1, 1)), np.zeros(1, np.int32))
    with pytest.raises(ValueError, match="must be in its schema"):
        write_shard_files(shard, depth, *args, inferred, objects)
    write_shard_files(shard, depth, *args, grasps.slice(0, 0), objects)


def test_every_image_gets_exactly_its_own_grasps_in_file_order(tmp_path, rng):
    columns = _columns(8, rng)
    columns["image_id"] = np.array([2, 0, 2, 0, 0, 2, 2, 0])  # image 1 has no grasps
    columns["candidate_id"] = np.arange(8)
    grasps = grasp_table(columns)
    objects = object_table(
        [{"object_id": o, "source": f"{o}.obj", "status": "ok"} for o in ("a", "b")]
    )
    create_dataset(tmp_path, job={}, gripper={}, evaluator={})
    shard = new_temp_shard(tmp_path, "s")
    depth = rng.random((3, 4, 4)).astype(np.float32)
    write_shard_files(
        shard,
        depth,
        np.tile(np.eye(3), (3, 1, 1)),
        np.tile(np.eye(4), (3, 1, 1)),
        np.array([0, 1, 1], np.int32),
        grasps,
        objects,
    )
    commit_shard(tmp_path, "s", shard, {"images": 3})
    images = open_dataset(str(tmp_path)).shard_images("s")
    assert len(images) == 3
    records = [images.record(i) for i in range(3)]
    assert [r.object_id for r in records] == ["a", "b", "b"]
    assert records[0].grasps.column("candidate_id").to_pylist() == [1, 3, 4, 7]
    assert records[1].grasps.num_rows == 0
    assert records[2].grasps.column("candidate_id").to_pylist() == [0, 2, 5, 6]
    np.testing.assert_array_equal(records[2].depth, depth[2])
    assert [r.image_id for r in open_dataset(str(tmp_path)).iter_images()] == [0, 1, 2]
    with pytest.raises(IndexError):
        images.record(3)
    assert set(METRIC_NAMES) <= set(records[0].grasps.column_names)
