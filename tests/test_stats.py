"""`gmd stats`: a dataset's density, as a detector sees it (schema/stats.py)."""

import contextlib
import io
import json

import numpy as np
import pyarrow as pa
import pytest

from gmd.schema.reader import open_dataset
from gmd.schema.stats import dataset_stats, image_coverage
from gmd.services.cli import main


def top_down_view(size=100):
    """A camera 1 m above the table looking straight down, and a 20 x 60 px box 10 cm tall
    (rows 40-59, columns 20-79)."""
    intrinsics = np.array([[100.0, 0, size / 2], [0, 100.0, size / 2], [0, 0, 1]])
    extrinsics = np.diag([1.0, -1.0, -1.0, 1.0])
    extrinsics[2, 3] = 1.0
    depth = np.ones((size, size), np.float32)
    depth[40:60, 20:80] = 0.9
    return depth, intrinsics, extrinsics


def rows(*grasps, label=1):
    """grasps.parquet rows of (u, v, angle, width_px, jaw_px) grasps."""
    columns = list(zip(*grasps, strict=True)) if grasps else [[]] * 5
    names = ("u", "v", "angle", "width_px", "jaw_px")
    table = {
        name: pa.array(values, pa.float64()) for name, values in zip(names, columns, strict=True)
    }
    table["label"] = pa.array([label] * len(grasps), pa.int8())
    return pa.table(table)


def test_coverage_is_the_share_of_object_pixels_under_the_positives_rectangles():
    depth, intrinsics, extrinsics = top_down_view()
    # One rectangle over the left half of the box (columns 20-49), one over the whole box.
    half = image_coverage(depth, intrinsics, extrinsics, rows((34.5, 49.5, 0.0, 30.0, 20.0)))
    whole = image_coverage(depth, intrinsics, extrinsics, rows((49.5, 49.5, 0.0, 60.0, 20.0)))
    assert half == pytest.approx(0.5, abs=0.05) and whole == pytest.approx(1.0, abs=0.05)
    # Turned by 90 degrees the same rectangle stands across the box: 20 of its 60 columns.
    turned = rows((49.5, 49.5, np.pi / 2, 60.0, 20.0))
    assert image_coverage(depth, intrinsics, extrinsics, turned) == pytest.approx(1 / 3, abs=0.05)
    # Negatives cover nothing; an image without object pixels has no coverage.
    negative = rows((49.5, 49.5, 0.0, 60.0, 20.0), label=0)
    assert image_coverage(depth, intrinsics, extrinsics, negative) == 0.0
    assert image_coverage(np.ones_like(depth), intrinsics, extrinsics, rows()) is None


def test_the_stats_agree_with_the_datasets_own_rows(small_dataset):
    ds = open_dataset(str(small_dataset))
    stats = dataset_stats(ds)
    in_image = [int(r.grasps.column("label").to_numpy().sum()) for r in ds.iter_images()]
    assert stats["images"] == len(in_image) == 4
    assert stats["positives_per_image"]["max"] == max(in_image)
    assert stats["share_of_images_with"]["at_least_1"] == np.mean(np.array(in_image) >= 1)
    grasps = ds.grasps().to_pandas()
    positives = grasps[grasps.label == 1].groupby("object_id").candidate_id.nunique()
    assert stats["per_object"] == {o: int(positives.get(o, 0)) for o in stats["per_object"]}
    assert stats["positives"] == positives.sum() > 0
    assert 0 < stats["coverage"]["max"] <= 1
    # The calibrated quality: on every grasp the fine stage judged, and on no other.
    judged = grasps.stage == "fine"
    assert grasps.quality[judged].notna().all() and grasps.quality[~judged].isna().all()
    assert sum(stats["quality_histogram"]["counts"]) == judged.sum() > 0


def test_gmd_stats_prints_json_and_draws(small_dataset, tmp_path):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["stats", str(small_dataset), "--plot", str(tmp_path / "stats.png")]) == 0
    printed = json.loads(out.getvalue())
    assert printed["objects"] == 2 and (tmp_path / "stats.png").stat().st_size > 0
