"""The consumer side of the format: planar grasps, the map-style loader, GR-ConvNet targets,
splits by object, and reading the Parquet files with other people's readers."""

import glob
import math

import numpy as np
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest
import zarr

from gmd.schema import (
    GRASPS_SCHEMA,
    SCHEMA_VERSION,
    GraspImageDataset,
    PlanarGrasps,
    collate,
    grasp_targets,
    open_dataset,
    split_by_object,
    with_targets,
)
from gmd.schema.metrics import in_force_closure


def _grasp(u, v, angle_deg, width, jaw, label=1, quality=None):
    return PlanarGrasps.from_arrays(
        [u],
        [v],
        [np.deg2rad(angle_deg)],
        [width],
        [jaw],
        labels=[label],
        quality=None if quality is None else [quality],
    )


def test_rectangles_round_trip_and_corner_order():
    grasps = PlanarGrasps.from_arrays(
        [10, 50], [20, 60], np.deg2rad([30, -80]), [40, 12], [8, 6], labels=[1, 0]
    )
    corners = grasps.to_rectangles()
    # Corner 0 to 1 is the opening along the axis, 1 to 2 the jaw across it.
    along = corners[:, 1] - corners[:, 0]
    assert np.allclose(np.linalg.norm(along, axis=1), [40, 12])
    assert np.allclose(np.linalg.norm(corners[:, 2] - corners[:, 1], axis=1), [8, 6])
    assert np.allclose(np.arctan2(along[:, 1], along[:, 0]), np.deg2rad([30, -80]))
    back = PlanarGrasps.from_rectangles(corners, grasps.labels)
    assert np.allclose(back.packed[:, :5], grasps.packed[:, :5])
    assert back.positives.center.tolist() == [[10, 20]]


def test_resampling_keeps_pixel_centres():
    # Pixel centre 0 of a 2-pixel image lies at 0.5 px from the edge; scaled by 4 it lies
    # at 2 px from the edge, which is pixel coordinate 1.5 of the 8-pixel image.
    grasps = _grasp(0, 1, 10, 4, 2).transformed(4, offset=(3, 0))
    assert grasps.center.tolist() == [[1.5 + 3, 5.5]]
    assert grasps.width.tolist() == [16] and grasps.jaw.tolist() == [8]
    assert grasps.angle == pytest.approx(np.deg2rad(10))


def test_text_lines():
    grasps = _grasp(100, 50.25, -45, 30, 10)
    assert grasps.to_jacquard_lines() == ["100.00;50.25;-45.00;30.00;10.00"]
    lines = grasps.to_cornell_lines()
    assert len(lines) == 4
    first, second = (np.array(line.split(), float) for line in lines[:2])
    # Along the axis at -45 degrees (towards -v, up the screen), 30 px long.
    assert np.allclose(second - first, [30 / math.sqrt(2), -30 / math.sqrt(2)], atol=0.01)


def test_targets_paint_the_centre_third_with_angle_and_width():
    # Edges at half pixels, so no pixel centre lies on an edge.
    maps = grasp_targets(_grasp(40, 30, 90, 33, 7), (64, 80))
    quality = maps["quality"]
    # A vertical grasp (along v): 11 px of its 33 px opening painted, 7 px across.
    assert quality[30, 40] == 1
    assert quality[30 + 5, 40] == 1 and quality[30 + 6, 40] == 0
    assert quality[30, 40 + 3] == 1 and quality[30, 40 + 4] == 0
    assert quality.sum() == 11 * 7
    # cos 2θ = -1 and sin 2θ = 0 for θ = 90 degrees; width in pixels.
    assert maps["cos"][30, 40] == pytest.approx(-1, abs=1e-6)
    assert maps["sin"][30, 40] == pytest.approx(0, abs=1e-6)
    assert maps["width"][30, 40] == pytest.approx(33)
    assert (maps["width"][quality == 0] == 0).all() and (maps["cos"][quality == 0] == 0).all()


def test_targets_ignore_negatives_and_let_better_grasps_win():
    negative = _grasp(20, 20, 0, 30, 10, label=0)
    assert grasp_targets(negative, (40, 40))["quality"].sum() == 0
    weak = _grasp(20, 20, 0, 30, 10, quality=0.3)
    strong = _grasp(22, 20, 45, 30, 10, quality=0.9)
    for parts in ([weak, strong], [strong, weak]):
        maps = grasp_targets(PlanarGrasps.concatenate(parts), (40, 40))
        assert maps["quality"][20, 21] == pytest.approx(0.9)
        assert maps["sin"][20, 21] == pytest.approx(1, abs=1e-6)  # sin 90° of the strong one


def test_split_by_object_is_disjoint_complete_and_seeded():
    ids = [f"obj-{i:03d}" for i in range(23)] * 3
    splits = split_by_object(ids, {"train": 0.7, "val": 0.1, "test": 0.2}, seed=4)
    assert [len(s) for s in splits.values()] == [16, 2, 5]
    members = [set(s) for s in splits.values()]
    assert set.union(*members) == set(ids)
    assert sum(len(s) for s in members) == 23
    assert split_by_object(ids, {"train": 0.7, "val": 0.1, "test": 0.2}, seed=4) == splits
    assert split_by_object(ids, {"train": 0.7, "val": 0.1, "test": 0.2}, seed=5) != splits
    with pytest.raises(ValueError, match="sum to 1"):
        split_by_object(ids, {"train": 0.7, "test": 0.2})


def test_loader_round_trip(small_dataset):
    ds = open_dataset(str(small_dataset))
    loader = GraspImageDataset(small_dataset)
    assert len(loader) == len(ds) == 4
    seen = 0
    for item in loader:
        group = zarr.open_group(str(small_dataset / "shards" / item["shard_id"] / "images.zarr"))
        assert np.array_equal(item["depth"], group["depth"][item["image_id"]])
        rows = pq.read_table(small_dataset / "shards" / item["shard_id"] / "grasps.parquet")
        rows = rows.filter(pc.equal(rows.column("image_id"), item["image_id"]))
        grasps = item["grasps"]
        assert len(grasps) == rows.num_rows > 0
        assert np.allclose(grasps.center[:, 0], rows.column("u").to_numpy())
        assert np.allclose(grasps.angle, rows.column("angle").to_numpy(), atol=1e-6)
        assert np.array_equal(grasps.labels, rows.column("label").to_numpy())
        # Grasp depth: the grasp centre is above the table, nearer the camera than the table
        # seen at the same pixel, and farther than nothing.
        assert (grasps.depth > 0).all() and np.isfinite(grasps.depth).all()
        assert item["object_id"] in ds.objects().column("object_id").to_pylist()
        seen += rows.num_rows
    assert seen == ds.grasps().num_rows
    with pytest.raises(IndexError):
        loader[len(loader)]


def test_split_datasets_share_no_object(small_dataset):
    loader = GraspImageDataset(small_dataset)
    splits = loader.split({"train": 0.5, "test": 0.5}, seed=0)
    train = {item["object_id"] for item in splits["train"]}
    test = {item["object_id"] for item in splits["test"]}
    assert train and test and not train & test
    assert len(splits["train"]) + len(splits["test"]) == len(loader)


def test_pytorch_dataloader_batches_images_targets_and_grasps(small_dataset):
    torch = pytest.importorskip("torch")
    loader = GraspImageDataset(small_dataset, transform=with_targets)
    batches = list(torch.utils.data.DataLoader(loader, batch_size=3, collate_fn=collate))
    assert [len(b["grasps"]) for b in batches] == [3, 1]
    first = batches[0]
    assert first["depth"].shape == (3, 160, 160) and first["depth"].dtype == torch.float32
    assert first["targets"]["quality"].shape == (3, 160, 160)
    # Every image of a labelled dataset has positives, so every quality map has some.
    assert (first["targets"]["quality"].flatten(1).amax(1) == 1).all()
    positives = sum(int(g.labels.sum()) for b in batches for g in b["grasps"])
    assert positives == int(
        open_dataset(str(small_dataset)).grasps().column("label").to_numpy().sum()
    )


def test_other_readers_open_the_parquet_files(small_dataset, tmp_path, monkeypatch):
    files = sorted(glob.glob(str(small_dataset / "shards" / "*" / "grasps.parquet")))
    table = pads.dataset(files, format="parquet").to_table()
    total = open_dataset(str(small_dataset)).grasps().num_rows
    assert table.num_rows == total
    assert pq.read_schema(files[0]).metadata[b"schema_version"].decode() == SCHEMA_VERSION
    assert pq.read_schema(files[0]).field("u").metadata[b"unit"] == b"px"
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    loaded = datasets.load_dataset("parquet", data_files=files, split="train")
    assert loaded.num_rows == total
    assert loaded.column_names == GRASPS_SCHEMA.names
    assert set(loaded["stage"]) <= {"provisional", "coarse", "fine"}
    objects = glob.glob(str(small_dataset / "shards" / "*" / "objects.parquet"))
    assert datasets.load_dataset("parquet", data_files=objects, split="train").num_rows == 2


def test_a_shard_that_kept_no_grasp_reads_beside_the_others(small_dataset, tmp_path, monkeypatch):
    from pathlib import Path

    from gmd.schema.writer import write_parquet

    files = sorted(glob.glob(str(small_dataset / "shards" / "*" / "grasps.parquet")))
    empty = tmp_path / "empty-grasps.parquet"
    write_parquet(GRASPS_SCHEMA.empty_table(), Path(empty))
    # No row group at all, the schema and its metadata kept.
    assert pq.ParquetFile(empty).num_row_groups == 0
    assert pq.read_schema(empty).equals(GRASPS_SCHEMA, check_metadata=True)
    total = open_dataset(str(small_dataset)).grasps().num_rows
    assert pads.dataset([*files, str(empty)], format="parquet").to_table().num_rows == total
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")
    # pyarrow's own empty file (one row group of 0 rows) is what datasets refuses.
    loaded = datasets.load_dataset("parquet", data_files=[*files, str(empty)], split="train")
    assert loaded.num_rows == total


def test_a_labeller_relabels_every_image_from_its_own_rows(small_dataset):
    def force_closure(rows):
        antipodal = rows.column("antipodal_angle").to_numpy(zero_copy_only=False)
        return in_force_closure(antipodal, 0.8).astype(int)

    dataset = open_dataset(str(small_dataset))

    def rows_of(item):
        table = dataset.grasps(item["shard_id"])
        return table.filter(pc.equal(table["image_id"], item["image_id"]))

    plain = GraspImageDataset(dataset)
    relabelled = GraspImageDataset(dataset, labeller=force_closure)
    changed = 0
    for i in range(len(plain)):
        before, after = plain[i]["grasps"], relabelled[i]["grasps"]
        np.testing.assert_array_equal(after.packed, before.packed)
        np.testing.assert_array_equal(after.labels, force_closure(rows_of(plain[i])))
        changed += int((after.labels != before.labels).sum())
    # Force closure is not the evaluator's label: some grasps must have changed.
    assert changed > 0
    # Splits keep the labeller.
    for part in relabelled.split({"a": 0.5, "b": 0.5}).values():
        item = part[0]
        np.testing.assert_array_equal(item["grasps"].labels, force_closure(rows_of(item)))


def test_explicit_negatives_give_a_mask_where_no_positive_paints():
    positive = _grasp(20, 20, 0, 12, 6)
    negative = _grasp(24, 20, 0, 12, 6, label=0)
    far = _grasp(5, 35, 0, 6, 4, label=0)
    maps = grasp_targets(PlanarGrasps.concatenate([positive, negative, far]), (40, 40))
    mask, painted = maps["negative"], maps["quality"] > 0
    # Negative pixels exist, and none where a positive paints (the positive wins).
    assert mask.sum() > 0 and not (mask.astype(bool) & painted).any()
    assert mask[35, 5] == 1 and mask[20, 20] == 0
    assert grasp_targets(positive, (40, 40))["negative"].sum() == 0
