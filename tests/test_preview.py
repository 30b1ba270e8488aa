"""Previews: the grid of images with grasps, the per-dataset plots and ``gmd preview``."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from gmd.schema.drawing import NEGATIVE, POSITIVE, draw_record
from gmd.schema.metrics import METRIC_NAMES
from gmd.schema.preview import (
    CAPTION_HEIGHT,
    GRID_GAP,
    PLOT_FILES,
    dataset_summary,
    draw_grid,
    pick_grid_images,
    plot_dataset,
)
from gmd.schema.reader import open_dataset
from gmd.services.cli import main

SIDE = 160  # the fixture's image size


def _grid_size(n: int, columns: int) -> tuple[int, int]:
    rows = -(-n // columns)
    return (
        columns * SIDE + (columns + 1) * GRID_GAP,
        rows * (SIDE + CAPTION_HEIGHT) + (rows + 1) * GRID_GAP,
    )


def _cell(grid: np.ndarray, k: int, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """The image and the caption band of cell ``k``."""
    left = GRID_GAP + (k % columns) * (SIDE + GRID_GAP)
    top = GRID_GAP + (k // columns) * (SIDE + CAPTION_HEIGHT + GRID_GAP)
    image = grid[top : top + SIDE, left : left + SIDE]
    caption = grid[top + SIDE : top + SIDE + CAPTION_HEIGHT, left : left + SIDE]
    return image, caption


def _distinct_rows(dataset) -> list[dict]:
    """One dict per grasp, read from the shards' Parquet files directly, not by our reader."""
    manifest = json.loads((dataset / "manifest.json").read_text())
    seen: dict[tuple, dict] = {}
    for shard_id in manifest["shards"]:
        table = pq.read_table(dataset / "shards" / shard_id / "grasps.parquet")
        for row in table.to_pylist():
            seen.setdefault((row["object_id"], row["candidate_id"]), row)
    return list(seen.values())


def test_grid_has_its_size_and_each_cell_is_its_image_with_grasps(small_dataset, tmp_path):
    grid = draw_grid(small_dataset, tmp_path / "grid.png", n_images=3, columns=2, max_grasps=5)
    pixels = np.asarray(Image.open(grid.path).convert("RGB"))
    assert (pixels.shape[1], pixels.shape[0]) == _grid_size(3, 2)
    assert grid.columns == 2 and len(grid.cells) == 3
    assert len({(c.shard_id, c.image_id) for c in grid.cells}) == 3
    records = {(r.shard_id, r.image_id): r for r in open_dataset(str(small_dataset)).iter_images()}
    for k, cell in enumerate(grid.cells):
        image, caption = _cell(pixels, k, 2)
        record = records[(cell.shard_id, cell.image_id)]
        assert record.object_id == cell.object_id
        # The cell is exactly that image drawn with the same grasps, not some other image.
        assert np.array_equal(image, np.asarray(draw_record(record, 5, 0)))
        assert image.std() > 5  # an object on a table, not a flat tile
        colours = {tuple(p) for p in image.reshape(-1, 3)}
        assert POSITIVE in colours or NEGATIVE in colours
        assert (caption < 100).all(axis=2).any()  # dark caption text on white
    # The fourth slot of the 2x2 layout stays empty.
    image, caption = _cell(pixels, 3, 2)
    assert (image == 255).all() and (caption == 255).all()


def test_grid_spreads_over_objects_and_is_deterministic(small_dataset, tmp_path):
    ds = open_dataset(str(small_dataset))
    objects = set(ds.objects().column("object_id").to_pylist())
    for seed in range(4):
        first_two = pick_grid_images(ds, 2, seed)
        assert {cell.object_id for cell in first_two} == objects  # one shard/object each
        assert pick_grid_images(ds, 2, seed) == first_two
    everything = pick_grid_images(ds, 10, seed=1)
    assert len(everything) == len(ds) == 4
    assert len(set(everything)) == 4
    # More images asked for than there are: all of them, in a near-square grid.
    grid = draw_grid(ds, tmp_path / "all.png", n_images=10, max_grasps=2, seed=1)
    assert grid.cells == tuple(everything) and grid.columns == 2
    assert Image.open(grid.path).size == _grid_size(4, 2)


def test_grid_rejects_bad_arguments(small_dataset, tmp_path):
    with pytest.raises(ValueError, match="at least one image"):
        draw_grid(small_dataset, tmp_path / "g.png", n_images=0)
    with pytest.raises(ValueError, match="column"):
        draw_grid(small_dataset, tmp_path / "g.png", n_images=2, columns=0)
    assert not (tmp_path / "g.png").exists()


def test_summary_counts_distinct_grasps_as_in_the_parquet_files(small_dataset):
    summary = dataset_summary(small_dataset)
    rows = _distinct_rows(small_dataset)
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    assert summary["grasp_rows"] == sum(s["grasps"] for s in manifest["shards"].values())
    # Each grasp is repeated once per view (two here): counted once.
    assert summary["grasps"] == len(rows) < summary["grasp_rows"]
    assert summary["positives"] == sum(r["label"] == 1 for r in rows) > 0
    assert summary["negatives"] == sum(r["label"] == 0 for r in rows) > 0
    stages = {r["stage"] for r in rows}
    assert set(summary["stages"]) == stages
    for stage, counts in summary["stages"].items():
        mine = [r for r in rows if r["stage"] == stage]
        assert counts == {
            "positives": sum(r["label"] == 1 for r in mine),
            "negatives": sum(r["label"] == 0 for r in mine),
        }
    # Per object they agree with the pipeline's own counts in objects.parquet.
    objects = open_dataset(str(small_dataset)).objects().to_pylist()
    assert [o["object_id"] for o in summary["objects"]] == [o["object_id"] for o in objects]
    for mine, theirs in zip(summary["objects"], objects, strict=True):
        assert (mine["positives"], mine["negatives"]) == (
            theirs["n_positive"],
            theirs["n_negative"],
        )
    for name in METRIC_NAMES:
        values = {
            label: sum(
                r[name] is not None and np.isfinite(r[name]) for r in rows if r["label"] == label
            )
            for label in (0, 1)
        }
        if values[0] + values[1] == 0:
            assert name in summary["skipped_metrics"]
        else:
            assert summary["metrics"][name]["positives"] == values[1]
            assert summary["metrics"][name]["negatives"] == values[0]


def test_plots_are_written_as_pngs(small_dataset, tmp_path):
    paths = plot_dataset(small_dataset, tmp_path / "plots")
    assert [p.name for p in paths] == list(PLOT_FILES)
    for path in paths:
        assert path.parent == tmp_path / "plots"
        with Image.open(path) as image:
            assert image.format == "PNG"
            image.verify()
        with Image.open(path) as image:
            pixels = np.asarray(image.convert("RGB"))
        assert pixels.shape[0] > 200 and pixels.shape[1] > 300
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10  # something was drawn
    # The label-balance bars are drawn in the grid's colours.
    balance = np.asarray(Image.open(paths[0]).convert("RGB")).reshape(-1, 3)
    assert (balance == POSITIVE).all(axis=1).any() and (balance == NEGATIVE).all(axis=1).any()


def test_a_metric_without_values_is_skipped_and_named(small_dataset, tmp_path):
    from matplotlib.figure import Figure

    from gmd.schema.dataset_plots import plot_metrics, summarise

    copy = tmp_path / "dataset"
    shutil.copytree(small_dataset, copy)
    for path in copy.glob("shards/*/grasps.parquet"):
        table = pq.read_table(path)
        index = table.schema.get_field_index("epsilon_quality")
        table = table.set_column(
            index, table.schema.field(index), pa.nulls(table.num_rows, pa.float64())
        )
        pq.write_table(table, path)
    summary, grasps = summarise(open_dataset(str(copy)))
    assert "epsilon_quality" in summary["skipped_metrics"]
    assert "epsilon_quality" not in summary["metrics"]
    figure = plot_metrics(Figure(), summary, grasps)
    assert len(figure.axes) == len(summary["metrics"])
    assert any("epsilon_quality" in text.get_text() for text in figure.texts)
    titles = [ax.get_title() for ax in figure.axes]
    assert not any(t.startswith("epsilon_quality") for t in titles)
    assert "grasp_width [m]" in titles  # titled with name and unit
    assert len(plot_dataset(copy, tmp_path / "plots")) == 3


def test_plots_name_matplotlib_when_it_is_missing(small_dataset, tmp_path, monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ModuleNotFoundError, match="matplotlib"):
        plot_dataset(small_dataset, tmp_path / "plots")
    code = main(
        ["preview", str(small_dataset), "--out", str(tmp_path / "p.png")]
        + ["--plots", str(tmp_path / "plots")]
    )
    assert code == 2
    assert "matplotlib" in capsys.readouterr().err


def test_the_schema_package_imports_without_matplotlib():
    code = (
        "import sys, gmd.schema, gmd.schema.preview, gmd.schema.dataset_plots; "
        "sys.exit(any(m.split('.')[0] == 'matplotlib' for m in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_cli_one_image_as_before(small_dataset, tmp_path, capsys):
    out = tmp_path / "one.png"
    assert main(["preview", str(small_dataset), "--out", str(out), "--image", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"dataset": str(small_dataset), "preview": str(out)}
    assert Image.open(out).size == (SIDE, SIDE)


def test_cli_grid_and_plots(small_dataset, tmp_path, capsys):
    out, plots = tmp_path / "grid.png", tmp_path / "plots"
    args = ["preview", str(small_dataset), "--out", str(out), "--grid", "3", "--columns", "3"]
    assert main([*args, "--max-grasps", "3", "--seed", "2", "--plots", str(plots)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["grid"]["path"] == str(out) and summary["grid"]["columns"] == 3
    assert len(summary["grid"]["images"]) == 3
    assert set(summary["grid"]["images"][0]) == {"shard_id", "image_id", "object_id"}
    assert Image.open(out).size == _grid_size(3, 3)
    assert summary["plots"] == [str(plots / name) for name in PLOT_FILES]
    assert all((plots / name).stat().st_size > 0 for name in PLOT_FILES)
    assert "preview" not in summary


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--columns", "2"], "--grid"),
        (["--grid", "0"], "at least one image"),
        (["--grid", "2", "--max-grasps", "-1"], "--max-grasps"),
    ],
)
def test_cli_rejects_bad_flags_in_one_line(small_dataset, tmp_path, capsys, extra, message):
    out = tmp_path / "x.png"
    assert main(["preview", str(small_dataset), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def test_cli_image_and_grid_exclude_each_other(small_dataset, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["preview", str(small_dataset), "--image", "0", "--grid", "2"])
    assert exit_.value.code == 2
    assert "not allowed with" in capsys.readouterr().err
