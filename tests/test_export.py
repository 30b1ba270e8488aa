"""Jacquard and Cornell exports, read back by readers written here from the format description
(docs/export.md) and compared with the dataset's own rows read with pyarrow and zarr."""

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gmd.schema import GRASPS_SCHEMA, OBJECTS_SCHEMA
from gmd.schema.export import export_dataset, parse_size
from gmd.schema.writer import commit_shard, create_dataset, new_temp_shard, write_shard_files

# Text files carry 2 decimals; the float32 source columns add a little more.
ROUNDING = 0.006
# Jacquard writes the angle itself, in degrees with 2 decimals.
JACQUARD_ANGLE = np.deg2rad(ROUNDING)


def _read_image(path):
    # imageio is what GR-ConvNet and GG-CNN read images with; it is not our dependency.
    imageio = pytest.importorskip("imageio.v2")
    return imageio.imread(path)


def _index(root):
    with open(root / "index.csv", newline="") as handle:
        return {row["file_id"]: row for row in csv.DictReader(handle)}


def _source(dataset, row):
    """The exported image's source: depth (h, w), intrinsics, extrinsics, grasp columns."""
    import zarr

    shard = Path(dataset) / "shards" / row["shard_id"]
    image_id = int(row["image_id"])
    group = zarr.open_group(shard / "images.zarr", mode="r")
    table = pq.read_table(shard / "grasps.parquet").to_pydict()
    keep = np.asarray(table["image_id"]) == image_id
    columns = ("u", "v", "angle", "width_px", "jaw_px", "label")
    grasps = {k: np.asarray(table[k], np.float64)[keep] for k in columns}
    return (
        group["depth"][image_id],
        group["intrinsics"][image_id],
        group["extrinsics"][image_id],
        grasps,
    )


def _heights(depth, intrinsics, extrinsics):
    """World z of every pixel's back-projected depth, metres (written out here on purpose)."""
    rows, cols = np.indices(depth.shape)
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1).reshape(-1, 3).astype(float)
    camera = (pixels @ np.linalg.inv(intrinsics).T) * depth.reshape(-1, 1)
    world = (camera - extrinsics[:3, 3]) @ extrinsics[:3, :3]  # R^T (p - t), row-wise
    return world[:, 2].reshape(depth.shape)


def _expected(grasps, label, scale, offset):
    """Dataset rows of one label mapped into the canvas: (n, 5) u, v, angle, width, jaw."""
    keep = grasps["label"] == label
    return np.column_stack(
        [
            (grasps["u"][keep] + 0.5) * scale - 0.5 + offset[0],
            (grasps["v"][keep] + 0.5) * scale - 0.5 + offset[1],
            grasps["angle"][keep],
            grasps["width_px"][keep] * scale,
            grasps["jaw_px"][keep] * scale,
        ]
    )


def _axis_difference(a, b):
    """Difference of axis angles (radians) modulo pi, in [-pi/2, pi/2)."""
    return (np.asarray(a) - np.asarray(b) + np.pi / 2) % np.pi - np.pi / 2


def _nearest_canvas_pixels(shape, scale, offset):
    """Canvas (row, col) of the pixel nearest each source pixel centre, as (h, w) arrays."""
    rows, cols = np.indices(shape)
    return (
        np.rint((rows + 0.5) * scale - 0.5 + offset[1]).astype(int),
        np.rint((cols + 0.5) * scale - 0.5 + offset[0]).astype(int),
    )


def _uniform_neighbourhood(values):
    """Pixels whose 3x3 neighbourhood (inside the image) all have the same boolean value."""
    padded = np.pad(values, 1, mode="edge")
    windows = [
        padded[i : i + values.shape[0], j : j + values.shape[1]] for i in range(3) for j in range(3)
    ]
    stack = np.stack(windows)
    return stack.all(axis=0) | (~stack).all(axis=0)


def _read_jacquard(path):
    """x;y;theta;w;h per line, every line ending in a newline: (n, 5) float64."""
    text = Path(path).read_text()
    assert text == "" or text.endswith("\n")
    lines = text.splitlines()
    return np.array([[float(v) for v in line.split(";")] for line in lines]).reshape(-1, 5)


def _read_cornell(path):
    """Four 'x y' lines per rectangle: (n, 4, 2) float64 corners (column, row)."""
    lines = [line for line in Path(path).read_text().splitlines() if line.strip()]
    assert len(lines) % 4 == 0
    return np.array([[float(v) for v in line.split()] for line in lines]).reshape(-1, 4, 2)


def _rectangle_grasps(corners):
    """Centre, axis angle (from corner 0 to 1, +x right, +y down), width |p1 - p0| and jaw
    |p2 - p1| of rectangles: (n, 5) float64."""
    along = corners[:, 1] - corners[:, 0]
    across = corners[:, 2] - corners[:, 1]
    center = corners.mean(axis=1)
    return np.column_stack(
        [
            center,
            np.arctan2(along[:, 1], along[:, 0]),
            np.hypot(along[:, 0], along[:, 1]),
            np.hypot(across[:, 0], across[:, 1]),
        ]
    )


def _assert_grasps_match(found, expected, angle_atol):
    """found, expected : (n, 5) u, v, angle (radians), width, jaw; in the dataset's order.
    angle_atol : float or (n,) radians."""
    assert found.shape == expected.shape
    np.testing.assert_allclose(found[:, [0, 1, 3, 4]], expected[:, [0, 1, 3, 4]], atol=ROUNDING * 4)
    assert (np.abs(_axis_difference(found[:, 2], expected[:, 2])) <= angle_atol).all()


def _corner_angle_atol(expected):
    # An angle taken from two rounded corners is as good as the rounding over the side's
    # length: some negatives have sub-pixel openings (contacts almost on one point).
    return 2 * ROUNDING / np.maximum(expected[:, 3], 1e-9) + 1e-4


@pytest.fixture(scope="module")
def jacquard(small_dataset, tmp_path_factory):
    # Through the command line, as a user runs it: `gmd export DATASET --format jacquard OUT`.
    import contextlib
    import io

    from gmd.services.cli import main

    out = tmp_path_factory.mktemp("export") / "jacquard"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert (
            main(["export", str(small_dataset), str(out), "--format", "jacquard", "--no-progress"])
            == 0
        )
    summary = json.loads(printed.getvalue())
    assert summary["size"] == [1024, 1024]
    return out, summary


@pytest.fixture(scope="module")
def cornell(small_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "cornell"
    return out, export_dataset(str(small_dataset), "cornell", out)


def test_jacquard_grasps_read_back_match_the_dataset(small_dataset, jacquard):
    root, summary = jacquard
    index = _index(root)
    manifest = json.loads((Path(small_dataset) / "manifest.json").read_text())
    n_images = sum(entry["images"] for entry in manifest["shards"].values())
    assert summary["images"] == len(index) > 0
    assert summary["images"] + summary["skipped_images"] == n_images
    assert json.loads((root / "export.json").read_text())["images"] == summary["images"]
    # The public loaders' glob and suffix replacements.
    grasp_files = sorted(root.glob("*/*_grasps.txt"))
    assert len(grasp_files) == len(index)
    written = 0
    for path in grasp_files:
        for suffix in ("perfect_depth.tiff", "RGB.png", "mask.png"):
            assert Path(str(path).replace("grasps.txt", suffix)).is_file()
        file_id = path.name[: -len("_grasps.txt")]
        row = index[file_id]
        # <k>_<folder>, in the object's folder; the index maps it back to the dataset.
        k, folder = file_id.split("_", 1)
        assert folder == row["folder"] == path.parent.name and k.isdigit()
        *_, grasps = _source(small_dataset, row)
        # A 160 px square becomes the whole 1024 canvas.
        scale = 1024 / 160
        assert float(row["scale"]) == pytest.approx(scale)
        assert (float(row["offset_u"]), float(row["offset_v"])) == (0.0, 0.0)
        lines = _read_jacquard(path)
        found = np.column_stack([lines[:, :2], np.deg2rad(lines[:, 2]), lines[:, 3:]])
        _assert_grasps_match(found, _expected(grasps, 1, scale, (0.0, 0.0)), JACQUARD_ANGLE)
        assert int(row["positives"]) == len(lines) > 0
        written += len(lines)
    assert summary["positives"] == summary["grasps"] == written
    assert summary["negatives"] == 0


def test_jacquard_images_are_the_source_resampled(small_dataset, jacquard):
    root, _ = jacquard
    for file_id, row in _index(root).items():
        folder = root / row["folder"]
        depth = _read_image(folder / f"{file_id}_perfect_depth.tiff")
        mask = _read_image(folder / f"{file_id}_mask.png")
        rgb = _read_image(folder / f"{file_id}_RGB.png")
        assert depth.dtype == np.float32 and depth.shape == (1024, 1024)
        assert mask.dtype == np.uint8 and mask.shape == (1024, 1024)
        assert set(np.unique(mask)) <= {0, 255}
        assert rgb.dtype == np.uint8 and rgb.shape == (1024, 1024, 3)
        assert (rgb[..., 0] == rgb[..., 1]).all() and (rgb[..., 1] == rgb[..., 2]).all()
        assert ((rgb[..., 0] > 0) == (depth > 0)).all()

        source, intrinsics, extrinsics, _ = _source(small_dataset, row)
        scale = float(row["scale"])
        rows, cols = _nearest_canvas_pixels(source.shape, scale, (0.0, 0.0))
        objects = (source > 0) & (_heights(source, intrinsics, extrinsics) > 0.002)
        assert objects.any()
        # At the canvas pixel nearest a source pixel centre (at most 0.5 / scale source pixels
        # away) the depth is the source depth, up to what interpolation over that distance
        # can change it.
        padded = np.pad(source, 1, mode="edge")
        windows = np.stack([padded[i : i + 160, j : j + 160] for i in range(3) for j in range(3)])
        spread = windows.max(axis=0) - windows.min(axis=0)
        error = np.abs(depth[rows, cols] - source)
        assert (error[objects] <= spread[objects] * 2 * 0.5 / scale + 1e-6).all()
        # The mask is the object, away from its outline where resampling blends.
        interior = _uniform_neighbourhood(objects)
        assert (mask[rows, cols][interior] == np.where(objects, 255, 0)[interior]).all()


def test_cornell_rectangles_read_back_match_the_dataset(small_dataset, cornell):
    root, summary = cornell
    index = _index(root)
    positive_files = sorted(root.glob("*/pcd*cpos.txt"))
    assert len(positive_files) == len(index) == summary["images"] > 0
    # Folder NN holds pcdNN00..pcdNN99, from 01.
    assert positive_files[0].relative_to(root).as_posix() == "01/pcd0100cpos.txt"
    # 160 x 160 fits a 640 x 480 frame at scale 3, centred horizontally.
    scale, offset = 3.0, (80.0, 0.0)
    totals = {1: 0, 0: 0}
    for path in positive_files:
        depth_path = Path(str(path).replace("cpos.txt", "d.tiff"))
        rgb_path = Path(str(depth_path).replace("d.tiff", "r.png"))
        depth, rgb = _read_image(depth_path), _read_image(rgb_path)
        assert depth.dtype == np.float32 and depth.shape == (480, 640)
        assert rgb.shape == (480, 640, 3)
        assert (depth[:, :80] == 0).all() and (depth[:, 560:] == 0).all()
        file_id = path.name[: -len("cpos.txt")]
        assert path.parent.name == file_id[3:-2]
        row = index[file_id]
        assert float(row["scale"]) == scale
        assert (float(row["offset_u"]), float(row["offset_v"])) == offset
        *_, grasps = _source(small_dataset, row)
        for label, name in ((1, "cpos.txt"), (0, "cneg.txt")):
            corners = _read_cornell(str(path).replace("cpos.txt", name))
            # Rectangles: corner 1 -> 2 is perpendicular to corner 0 -> 1.
            along, across = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1]
            length_along, length_across = np.hypot(*along.T), np.hypot(*across.T)
            cosine = (along * across).sum(axis=1) / length_along / length_across
            assert (np.abs(cosine) <= 2 * ROUNDING * (1 / length_along + 1 / length_across)).all()
            expected = _expected(grasps, label, scale, offset)
            _assert_grasps_match(_rectangle_grasps(corners), expected, _corner_angle_atol(expected))
            totals[label] += len(corners)
        assert int(row["positives"]) > 0
    assert (summary["positives"], summary["negatives"]) == (totals[1], totals[0])


def test_native_size_keeps_depth_grasps_and_geometry(small_dataset, tmp_path):
    out = tmp_path / "native"
    out.mkdir()  # an empty OUT is fine
    summary = export_dataset(str(small_dataset), "jacquard", out, size=None)
    assert summary["size"] is None
    for file_id, row in _index(out).items():
        source, intrinsics, extrinsics, grasps = _source(small_dataset, row)
        folder = out / row["folder"]
        depth = _read_image(folder / f"{file_id}_perfect_depth.tiff")
        np.testing.assert_array_equal(depth, source)
        mask = _read_image(folder / f"{file_id}_mask.png")
        objects = (source > 0) & (_heights(source, intrinsics, extrinsics) > 0.002)
        np.testing.assert_array_equal(mask == 255, objects)
        lines = _read_jacquard(folder / f"{file_id}_grasps.txt")
        found = np.column_stack([lines[:, :2], np.deg2rad(lines[:, 2]), lines[:, 3:]])
        _assert_grasps_match(found, _expected(grasps, 1, 1.0, (0.0, 0.0)), JACQUARD_ANGLE)


def _synthetic_dataset(root, shape=(40, 60)):
    """One image seen from 0.5 m straight above: table, a 5 cm box, and a hole (no hit)."""
    height, width = shape
    depth = np.full(shape, 0.5, np.float32)
    depth[10:30, 20:35] = 0.45
    depth[10:30, 35:40] = 0.0  # touching the box: nothing may be invented between them
    intrinsics = np.array([[50.0, 0, (width - 1) / 2], [0, 50.0, (height - 1) / 2], [0, 0, 1]])
    # Camera at (0, 0, 0.5) looking down: x right = world +x, y down = world -y.
    extrinsics = np.diag([1.0, -1.0, -1.0, 1.0])
    extrinsics[2, 3] = 0.5
    values = {
        "image_id": [0, 0, 0],
        "object_id": ["box"] * 3,
        "candidate_id": [0, 1, 2],
        "u": [27.0, 25.0, 30.0],
        "v": [20.0, 15.0, 25.0],
        "angle": [0.0, 0.5, -1.2],
        "width_px": [20.0, 18.0, 16.0],
        "jaw_px": [4.0, 4.0, 4.0],
        "x": [0.0] * 3,
        "y": [0.0] * 3,
        "z": [0.02] * 3,
        "phi": [0.0] * 3,
        "width": [0.04] * 3,
        "label": [1, 1, 0],
        "stage": ["provisional"] * 3,
    }
    columns = {}
    for field in GRASPS_SCHEMA:
        if field.name == "stage":
            columns[field.name] = pa.array(values["stage"]).dictionary_encode().cast(field.type)
        elif field.name in values:
            columns[field.name] = pa.array(values[field.name], field.type)
        else:
            columns[field.name] = pa.nulls(3, field.type)
    grasps = pa.Table.from_pydict(columns, schema=GRASPS_SCHEMA)
    objects = pa.Table.from_pylist(
        [{"object_id": "box", "source": "box.stl", "status": "ok"}], schema=OBJECTS_SCHEMA
    )
    create_dataset(root, job={}, gripper={}, evaluator={"id": "provisional"})
    temp = new_temp_shard(root, "shard-00000")
    write_shard_files(
        temp,
        depth[None],
        intrinsics[None],
        extrinsics[None],
        np.zeros(1, np.int32),
        grasps,
        objects,
    )
    commit_shard(root, "shard-00000", temp, {"objects": 1, "images": 1, "grasps": 3})
    return depth, values


def test_non_square_images_are_fitted_centred_and_holes_stay_holes(tmp_path):
    source, values = _synthetic_dataset(tmp_path / "dataset")
    out = tmp_path / "out"
    export_dataset(str(tmp_path / "dataset"), "jacquard", out, size=1024)
    (row,) = _index(out).values()
    assert row["object_id"] == "box" and row["folder"].startswith("box-")
    scale = 1024 / 60
    offset = (0.0, (1024 - 40 * scale) / 2)
    assert float(row["scale"]) == pytest.approx(scale)
    assert float(row["offset_v"]) == pytest.approx(offset[1])
    folder = out / row["folder"]
    depth = _read_image(folder / f"{row['file_id']}_perfect_depth.tiff")
    mask = _read_image(folder / f"{row['file_id']}_mask.png")
    # Padding above and below the fitted image is "no hit"; the image itself is all hit
    # except the hole.
    top = int(np.ceil(offset[1] - 0.5))
    assert (depth[:top] == 0).all() and (depth[1024 - top :] == 0).all()
    # Between the box (0.45 m) and the hole (0) no depth is invented.
    assert not ((depth > 0) & (depth < 0.45 - 1e-6)).any()
    rows, cols = _nearest_canvas_pixels(source.shape, scale, offset)
    np.testing.assert_array_equal(depth[rows, cols][source == 0], 0)
    # The box is 5 cm above the table: exactly its pixels are the mask, away from its edge.
    box = source == np.float32(0.45)
    interior = _uniform_neighbourhood(box) & _uniform_neighbourhood(source > 0)
    assert (mask[rows, cols][interior] == np.where(box, 255, 0)[interior]).all()
    lines = _read_jacquard(folder / f"{row['file_id']}_grasps.txt")
    columns = ("u", "v", "angle", "width_px", "jaw_px", "label")
    grasps = {k: np.asarray(values[k], np.float64) for k in columns}
    found = np.column_stack([lines[:, :2], np.deg2rad(lines[:, 2]), lines[:, 3:]])
    _assert_grasps_match(found, _expected(grasps, 1, scale, offset), JACQUARD_ANGLE)


def test_unknown_format_and_a_used_out_are_refused(small_dataset, tmp_path):
    with pytest.raises(ValueError, match="unknown export format 'voc'"):
        export_dataset(str(small_dataset), "voc", tmp_path / "a")
    assert not (tmp_path / "a").exists()
    used = tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not an empty directory"):
        export_dataset(str(small_dataset), "jacquard", used)
    assert [p.name for p in used.iterdir()] == ["notes.txt"]
    with pytest.raises(ValueError, match="size"):
        export_dataset(str(small_dataset), "cornell", tmp_path / "b", size="big")


def test_a_failed_export_leaves_nothing(small_dataset, tmp_path, monkeypatch):
    import gmd.schema.export as export

    def full_disk(path, pixels):
        raise OSError("no space left on device")

    monkeypatch.setattr(export, "_write_png", full_disk)
    with pytest.raises(OSError, match="no space"):
        export_dataset(str(small_dataset), "cornell", tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_sizes_parse():
    assert parse_size("default", "jacquard") == (1024, 1024)
    assert parse_size("default", "cornell") == (640, 480)
    assert parse_size("640x480", "cornell") == (640, 480)
    assert parse_size(512, "jacquard") == parse_size("512", "jacquard") == (512, 512)
    assert parse_size("native", "jacquard") is None and parse_size(None, "cornell") is None
