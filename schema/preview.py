"""Previews of a dataset: images with their grasps drawn (one, or a grid), and per-dataset
plots of label balance, grasps per object and metric distributions, as PNG files.

Images are drawn with Pillow; the plots need matplotlib, imported only where they are made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from gmd.schema.conventions import grasp_corners
from gmd.schema.metrics import METRIC_NAMES, METRIC_SPECS
from gmd.schema.reader import Dataset, ImageRecord, ShardImages, open_dataset
from gmd.schema.tables import DECISION_STAGES

POSITIVE = (40, 200, 60)
NEGATIVE = (220, 40, 40)


def depth_to_gray(depth: np.ndarray) -> np.ndarray:
    """(h, w) uint8 of height above the table: the table dark, the object bright.

    The table is the plane fitted to the image border's depth (the object is in the middle),
    so a tilted camera's depth gradient does not drown the object.
    """
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape, np.uint8)
    rows, cols = np.indices(depth.shape)
    border = valid & (
        (rows < 10) | (cols < 10) | (rows >= depth.shape[0] - 10) | (cols >= depth.shape[1] - 10)
    )
    if border.sum() >= 3:
        design = np.column_stack([cols[border], rows[border], np.ones(border.sum())])
        plane, *_ = np.linalg.lstsq(design, depth[border], rcond=None)
        table = plane[0] * cols + plane[1] * rows + plane[2]
    else:
        table = np.full(depth.shape, depth[valid].max())
    height = np.where(valid, table - depth, 0.0)
    top = max(float(np.percentile(height[valid], 99.9)), 1e-3)
    gray = (np.clip(height / top, 0, 1) * 205 + 50).astype(np.uint8)
    gray[~valid] = 0
    return gray


def draw_record(record: ImageRecord, max_grasps: int = 25, seed: int = 0):
    """A PIL image of ``record`` with up to ``max_grasps`` grasps of each label drawn."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(depth_to_gray(record.depth)).convert("RGB")
    draw = ImageDraw.Draw(image)
    table = record.grasps
    labels = table.column("label").to_numpy()
    rng = np.random.default_rng(seed)
    # Negatives first, so positives stay visible on top.
    for label, color in ((0, NEGATIVE), (1, POSITIVE)):
        rows = np.flatnonzero(labels == label)
        if len(rows) > max_grasps:
            rows = np.sort(rng.choice(rows, max_grasps, replace=False))
        if not len(rows):
            continue
        cols = {
            k: table.column(k).to_numpy()[rows] for k in ("u", "v", "angle", "width_px", "jaw_px")
        }
        corners = grasp_corners(
            cols["u"], cols["v"], cols["angle"], cols["width_px"], cols["jaw_px"]
        )
        for rectangle in corners:
            points = [tuple(p) for p in rectangle]
            draw.line([*points, points[0]], fill=color, width=2)
    return image


def _open(dataset: Dataset | str | Path) -> Dataset:
    return dataset if isinstance(dataset, Dataset) else open_dataset(str(dataset))


def draw_preview(
    dataset: Dataset | str,
    out: Path | str,
    image: int | None = None,
    max_grasps: int = 25,
    seed: int = 0,
) -> Path:
    """Write a PNG of one image of ``dataset`` with its grasps; returns its path.

    ``image`` counts images across committed shards in order; by default the first image
    that has both positive and negative grasps (else the first with any) is drawn.
    ``seed`` picks which grasps are drawn where there are more than ``max_grasps``.

    Raises
    ------
    LookupError
        when the dataset has no such image, or no image with grasps.
    """
    ds = _open(dataset)
    chosen = None
    fallback = None
    for index, record in enumerate(ds.iter_images()):
        if image is not None:
            if index == image:
                chosen = record
                break
            continue
        labels = record.grasps.column("label").to_numpy()
        if fallback is None and len(labels):
            fallback = record
        if labels.any() and not labels.all():
            chosen = record
            break
    chosen = chosen or (fallback if image is None else None)
    if chosen is None:
        raise LookupError(
            f"{dataset} has no image {image}" if image is not None else f"{dataset} has no grasps"
        )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    draw_record(chosen, max_grasps, seed).save(out)
    return out


# Grid layout, in pixels: white gaps around and between cells, a caption band under each
# image. Public so that callers (and tests) can compute the grid's size.
GRID_GAP = 4
CAPTION_HEIGHT = 14
CAPTION_FONT_SIZE = 11


@dataclass(frozen=True)
class GridCell:
    """One image of a grid: where it comes from in the dataset."""

    shard_id: str
    image_id: int
    object_id: str


@dataclass(frozen=True)
class GridPreview:
    """What :func:`draw_grid` wrote.

    Attributes
    ----------
    path : the PNG
    cells : the images drawn, row by row
    columns : cells per row
    """

    path: Path
    cells: tuple[GridCell, ...]
    columns: int


def pick_grid_images(dataset: Dataset | str, n_images: int, seed: int = 0) -> list[GridCell]:
    """Choose up to ``n_images`` images spread over shards and objects, deterministic in ``seed``.

    Shards are visited in a seeded random order and only as many are read as needed (a
    large dataset has thousands); within a shard its objects take turns, those with grasps
    first, each giving a random one of its views; the shards then take turns too. So the
    first picks are all different shards, then all different objects.
    """
    if n_images < 1:
        raise ValueError(f"a grid needs at least one image, not {n_images}")
    ds = _open(dataset)
    rng = np.random.default_rng(seed)
    per_shard: list[list[GridCell]] = []
    for index in rng.permutation(len(ds.shard_ids)):
        shard_id = ds.shard_ids[index]
        objects = ds.objects(shard_id)
        object_index = ds.images_group(shard_id)["object_index"][...]
        has_grasps = (
            objects.column("n_positive").to_numpy() + objects.column("n_negative").to_numpy()
        ) > 0
        names = objects.column("object_id").to_pylist()
        queues = []
        for row in rng.permutation(len(names)):
            views = rng.permutation(np.flatnonzero(object_index == row))
            if len(views):
                queues.append((not has_grasps[row], [int(v) for v in views]))
        # Stable sort: objects with grasps first, the seeded order kept within each kind.
        queues.sort(key=lambda queue: queue[0])
        cells = [
            GridCell(shard_id, view, names[object_index[view]])
            for view in _take_turns([views for _, views in queues])
        ]
        if cells:
            per_shard.append(cells)
        if sum(map(len, per_shard)) >= n_images and len(per_shard) >= n_images:
            break
    return _take_turns(per_shard)[:n_images]


def _take_turns(queues: list[list]) -> list:
    """Round robin: the first item of every queue, then every second item, and so on."""
    longest = max(map(len, queues), default=0)
    return [queue[k] for k in range(longest) for queue in queues if k < len(queue)]


def draw_grid(
    dataset: Dataset | str,
    out: Path | str,
    n_images: int = 16,
    columns: int | None = None,
    max_grasps: int = 25,
    seed: int = 0,
) -> GridPreview:
    """Write a PNG grid of several images of ``dataset``, each with its grasps drawn.

    Images are chosen by :func:`pick_grid_images` (spread over shards and objects, by
    ``seed``); each is drawn at its own size by :func:`draw_record` with the object id as
    a caption under it. Fewer cells are drawn where the dataset has fewer images.

    Parameters
    ----------
    dataset : dataset, its path or fsspec URL
    out : the PNG to write
    n_images : how many images at most
    columns : cells per row, at most the cells drawn; default ``ceil(sqrt(cells))``, a
        near-square grid
    max_grasps : grasps drawn per label and image
    seed : which images, and which grasps where there are more than ``max_grasps``

    Returns
    -------
    GridPreview
        the path, the cells drawn and the number of columns. The PNG is
        ``columns * w + (columns + 1) * GRID_GAP`` pixels wide and
        ``rows * (h + CAPTION_HEIGHT) + (rows + 1) * GRID_GAP`` high, with ``(h, w)`` the
        largest image drawn.

    Raises
    ------
    ValueError
        when ``n_images`` or ``columns`` is below 1 or ``max_grasps`` below 0.
    LookupError
        when the dataset has no images.
    """
    from PIL import Image, ImageDraw

    if columns is not None and columns < 1:
        raise ValueError(f"a grid needs at least one column, not {columns}")
    if max_grasps < 0:
        raise ValueError(f"max_grasps must be at least 0, not {max_grasps}")
    ds = _open(dataset)
    cells = pick_grid_images(ds, n_images, seed)
    if not cells:
        raise LookupError(f"{ds.url} has no images")
    tiles = [draw_record(record, max_grasps, seed) for record in _records(ds, cells)]
    columns = min(columns or math.ceil(math.sqrt(len(cells))), len(cells))
    rows = math.ceil(len(cells) / columns)
    width = max(tile.width for tile in tiles)
    height = max(tile.height for tile in tiles)
    pitch_x, pitch_y = width + GRID_GAP, height + CAPTION_HEIGHT + GRID_GAP
    grid = Image.new("RGB", (columns * pitch_x + GRID_GAP, rows * pitch_y + GRID_GAP), "white")
    draw = ImageDraw.Draw(grid)
    font = _caption_font()
    for k, (cell, tile) in enumerate(zip(cells, tiles, strict=True)):
        left = GRID_GAP + (k % columns) * pitch_x
        top = GRID_GAP + (k // columns) * pitch_y
        # A smaller image sits centred on black, the colour of "no depth".
        grid.paste((0, 0, 0), (left, top, left + width, top + height))
        grid.paste(tile, (left + (width - tile.width) // 2, top + (height - tile.height) // 2))
        caption = _fit(draw, cell.object_id, font, width)
        draw.text((left, top + height + 1), caption, fill=(0, 0, 0), font=font)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out)
    return GridPreview(out, tuple(cells), columns)


def _records(ds: Dataset, cells: list[GridCell]) -> list[ImageRecord]:
    """The chosen images with their grasps, reading each shard's tables once."""
    shards: dict[str, ShardImages] = {}
    for cell in cells:
        if cell.shard_id not in shards:
            shards[cell.shard_id] = ds.shard_images(cell.shard_id)
    return [shards[cell.shard_id].record(cell.image_id) for cell in cells]


def _caption_font():
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=CAPTION_FONT_SIZE)
    except (TypeError, ImportError, OSError):
        # Pillow before 10.1, or without FreeType, has only its fixed bitmap font.
        return ImageFont.load_default()


def _fit(draw, text: str, font, width: int) -> str:
    """``text``, cut at the front to fit ``width`` px: an object id's end is its distinct part."""
    if draw.textlength(text, font=font) <= width:
        return text
    while len(text) > 1 and draw.textlength("..." + text, font=font) > width:
        text = text[1:]
    return "..." + text


# Above this many objects one bar per object is unreadable: plot their distribution instead.
MAX_OBJECT_BARS = 60
PLOT_FILES = ("label_balance.png", "grasps_per_object.png", "metric_distributions.png")


def _distinct_grasps(table: pa.Table) -> pa.Table:
    """One row per grasp: grasps.parquet has one per (image, grasp)."""
    # Every grasp is repeated once per image of its object with the same world, label and
    # metric columns; counted by row it would weigh n_views times (and objects with more
    # views more). The first row of each (object_id, candidate_id) stands for the grasp.
    rows = table.append_column("_row", pa.array(np.arange(table.num_rows, dtype=np.int64)))
    first = rows.group_by(["object_id", "candidate_id"], use_threads=False).aggregate(
        [("_row", "min")]
    )
    return table.take(np.sort(first.column("_row_min").to_numpy()))


def _summarise(ds: Dataset) -> tuple[dict[str, Any], pa.Table]:
    rows = ds.grasps()
    grasps = _distinct_grasps(rows)
    labels = grasps.column("label").to_numpy()
    stages = pc.cast(grasps.column("stage"), pa.string()).to_numpy(zero_copy_only=False)
    present = set(stages.tolist())
    order = [s for s in DECISION_STAGES if s in present] + sorted(present - set(DECISION_STAGES))
    objects = ds.objects()
    object_ids = objects.column("object_id").to_pylist()
    # Counted by bincount over object rows, not by a mask per object: a corpus has
    # thousands of objects and a dataset millions of grasps.
    grasp_rows = pc.fill_null(
        pc.index_in(grasps.column("object_id"), value_set=objects.column("object_id")), -1
    ).to_numpy()
    known = grasp_rows >= 0
    positives = np.bincount(grasp_rows[known & (labels == 1)], minlength=len(object_ids))
    negatives = np.bincount(grasp_rows[known & (labels == 0)], minlength=len(object_ids))
    per_object = [
        {
            "object_id": object_id,
            "shard_id": shard_id,
            "status": status,
            "positives": int(positives[k]),
            "negatives": int(negatives[k]),
        }
        for k, (object_id, shard_id, status) in enumerate(
            zip(
                object_ids,
                objects.column("shard_id").to_pylist(),
                objects.column("status").to_pylist(),
                strict=True,
            )
        )
    ]
    metrics, skipped = {}, []
    for name in METRIC_NAMES:
        values = grasps.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        finite = np.isfinite(values)  # nulls arrive as NaN
        if not finite.any():
            skipped.append(name)
            continue
        metrics[name] = {
            "unit": METRIC_SPECS[name].unit,
            "positives": int((finite & (labels == 1)).sum()),
            "negatives": int((finite & (labels == 0)).sum()),
        }
    summary = {
        "grasp_rows": rows.num_rows,
        "grasps": int(len(labels)),
        "positives": int((labels == 1).sum()),
        "negatives": int((labels == 0).sum()),
        "stages": {
            stage: {
                "positives": int(((stages == stage) & (labels == 1)).sum()),
                "negatives": int(((stages == stage) & (labels == 0)).sum()),
            }
            for stage in order
        },
        "objects": per_object,
        "metrics": metrics,
        "skipped_metrics": skipped,
    }
    return summary, grasps


def dataset_summary(dataset: Dataset | str) -> dict[str, Any]:
    """The numbers :func:`plot_dataset` draws, counted over distinct grasps.

    A grasp is counted once, not once per image of its object (grasps.parquet has one row
    per image and grasp); it is identified by ``(object_id, candidate_id)``.

    Returns
    -------
    dict, JSON-serialisable:
        ``grasp_rows`` : rows of grasps.parquet over all committed shards
        ``grasps``, ``positives``, ``negatives`` : distinct grasps
        ``stages`` : ``{stage: {"positives": n, "negatives": n}}`` for the decision stages
        present, in pipeline order (provisional, coarse, fine)
        ``objects`` : per object of objects.parquet, failed ones included, in dataset order:
        ``object_id``, ``shard_id``, ``status``, ``positives``, ``negatives``
        ``metrics`` : ``{name: {"unit": ..., "positives": n, "negatives": n}}``, the number
        of finite values per label, for every metric with at least one
        ``skipped_metrics`` : the metrics with no value at all, in registry order
    """
    return _summarise(_open(dataset))[0]


def plot_dataset(dataset: Dataset | str, out_dir: Path | str) -> list[Path]:
    """Write the per-dataset plots of ``dataset`` as PNGs into ``out_dir``.

    ``label_balance.png``: positives and negatives overall and per decision stage;
    ``grasps_per_object.png``: positives and negatives of every object (a histogram over
    objects above ``MAX_OBJECT_BARS`` of them); ``metric_distributions.png``: histograms of
    every metric with values, positives against negatives, each normalised to its label's
    number of values; metrics with no value are named in the figure. All counts are of
    distinct grasps, as :func:`dataset_summary` gives them.

    Returns
    -------
    list of Path, the files written, in the order above.

    Raises
    ------
    ModuleNotFoundError
        when matplotlib is not installed.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ModuleNotFoundError as error:
        raise ModuleNotFoundError(
            "gmd preview plots need matplotlib: pip install matplotlib"
        ) from error
    ds = _open(dataset)
    summary, grasps = _summarise(ds)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = (
        _plot_label_balance(Figure(), summary),
        _plot_objects(Figure(), summary),
        _plot_metrics(Figure(), summary, grasps),
    )
    paths = []
    for name, figure in zip(PLOT_FILES, figures, strict=True):
        # A Figure on its own Agg canvas, not pyplot: no global backend switch in the
        # caller's process (a notebook keeps its own) and nothing left open afterwards.
        FigureCanvasAgg(figure)
        figure.savefig(out_dir / name, dpi=100)
        paths.append(out_dir / name)
    return paths


def _rgb(color: tuple[int, int, int]) -> tuple[float, ...]:
    return tuple(c / 255 for c in color)


def _plot_label_balance(figure, summary: dict[str, Any]):
    groups = {"all": summary, **summary["stages"]}
    figure.set_size_inches(max(4.0, 1.6 * len(groups) + 1.5), 3.8)
    ax = figure.add_subplot()
    x = np.arange(len(groups))
    for offset, key, color in ((-0.2, "positives", POSITIVE), (0.2, "negatives", NEGATIVE)):
        bars = ax.bar(
            x + offset, [g[key] for g in groups.values()], 0.4, color=_rgb(color), label=key
        )
        ax.bar_label(bars, fontsize=8)
    ax.set_xticks(x, [f"{name}\nstage" if name != "all" else name for name in groups])
    ax.set_ylabel("grasps")
    ax.set_title(
        f"label balance: {summary['grasps']} distinct grasps ({summary['grasp_rows']} rows)"
    )
    ax.legend(frameon=False)
    ax.margins(y=0.12)
    figure.tight_layout()
    return figure


def _plot_objects(figure, summary: dict[str, Any]):
    objects = summary["objects"]
    failed = sum(o["status"] != "ok" for o in objects)
    empty = sum(o["positives"] + o["negatives"] == 0 for o in objects)
    title = f"grasps per object: {len(objects)} objects, {failed} failed, {empty} with no grasps"
    positives = np.array([o["positives"] for o in objects])
    negatives = np.array([o["negatives"] for o in objects])
    if len(objects) <= MAX_OBJECT_BARS:
        figure.set_size_inches(7.5, max(2.5, 0.28 * len(objects) + 1.3))
        ax = figure.add_subplot()
        y = np.arange(len(objects))
        ax.barh(y - 0.2, positives, 0.4, color=_rgb(POSITIVE), label="positives")
        ax.barh(y + 0.2, negatives, 0.4, color=_rgb(NEGATIVE), label="negatives")
        names = [o["object_id"] + (" (failed)" if o["status"] != "ok" else "") for o in objects]
        ax.set_yticks(y, names, fontsize=7)
        ax.invert_yaxis()  # dataset order, top to bottom
        ax.set_xlabel("grasps")
    else:
        figure.set_size_inches(7.5, 4.0)
        ax = figure.add_subplot()
        edges = np.histogram_bin_edges(np.concatenate([positives, negatives]), bins=30)
        for counts, key, color in (
            (positives, "positives", POSITIVE),
            (negatives, "negatives", NEGATIVE),
        ):
            ax.hist(counts, edges, color=_rgb(color), alpha=0.5, label=key)
        ax.set_xlabel("grasps of one object")
        ax.set_ylabel("objects")
    ax.set_title(title, fontsize=10)
    ax.legend(frameon=False, fontsize=8)
    figure.tight_layout()
    return figure


def _bin_edges(values: np.ndarray) -> tuple[np.ndarray, bool]:
    """Shared histogram edges for one metric, and whether outliers were clipped into them.

    Few integer values (0/1 flags, contact counts, shake levels) get one bin per integer;
    others 30 bins over their range, or over the 0.5-99.5th percentiles where the full range
    is more than three times wider, so that a few extreme values do not squeeze everything
    else into one bar.
    """
    unique = np.unique(values)
    if len(unique) <= 12 and np.all(unique == np.round(unique)):
        return np.arange(unique[0] - 0.5, unique[-1] + 1.0), False
    if unique[-1] <= unique[0]:
        return np.array([unique[0] - 0.5, unique[0] + 0.5]), False
    low, high = np.percentile(values, [0.5, 99.5])
    if high > low and unique[-1] - unique[0] > 3 * (high - low):
        return np.linspace(low, high, 31), True
    return np.linspace(unique[0], unique[-1], 31), False


def _plot_metrics(figure, summary: dict[str, Any], grasps: pa.Table):
    names = list(summary["metrics"])
    skipped = summary["skipped_metrics"]
    columns = 6
    rows = max(1, math.ceil(len(names) / columns))
    figure.set_size_inches(2.6 * columns, 2.1 * rows + 1.1)
    labels = grasps.column("label").to_numpy()
    for k, name in enumerate(names):
        ax = figure.add_subplot(rows, columns, k + 1)
        values = grasps.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        finite = np.isfinite(values)
        edges, clipped = _bin_edges(values[finite])
        for label, key, color in ((1, "positives", POSITIVE), (0, "negatives", NEGATIVE)):
            mine = values[finite & (labels == label)]
            if not len(mine):
                continue
            # Each label normalised to its own values: coarse negatives often lack a
            # metric, so raw counts would compare the pipeline, not the grasps.
            # One filled outline per histogram, not a rectangle per bar: 36 panels of
            # bars took seconds to lay out and draw.
            ax.hist(
                np.clip(mine, edges[0], edges[-1]),
                edges,
                weights=np.full(len(mine), 1 / len(mine)),
                histtype="stepfilled",
                color=_rgb(color),
                alpha=0.5,
                label=f"{key[:3]} n={len(mine)}",
            )
        unit = METRIC_SPECS[name].unit
        ax.set_title(f"{name} [{unit}]" + (" *" if clipped else ""), fontsize=8)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5, frameon=False)
    figure.suptitle(
        "metric distributions, positives (green) against negatives (red): distinct grasps, "
        "each label's histogram sums to 1; * = range clipped to the 0.5-99.5th percentiles",
        fontsize=9,
    )
    note = "skipped, no values: " + ", ".join(skipped) if skipped else "no metric skipped"
    figure.text(0.01, 0.005, note, fontsize=7, va="bottom", wrap=True)
    # Fixed margins in inches rather than tight_layout, which measured every tick label of
    # 36 panels (seconds); room for the title above and two lines of skipped names below.
    height = figure.get_figheight()
    figure.subplots_adjust(
        left=0.03, right=0.99, bottom=0.75 / height, top=1 - 0.6 / height, wspace=0.3, hspace=0.75
    )
    return figure
