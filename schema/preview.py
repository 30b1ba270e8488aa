"""Previews of a dataset as PNG files: images with their grasps drawn (one, or a grid), and
the per-dataset plots of label balance, grasps per object and metric distributions.

One image is drawn with Pillow by ``gmd.schema.drawing``; the plots' numbers and figures are
``gmd.schema.dataset_plots``'s, and need matplotlib, imported only where they are written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gmd.schema.dataset_plots import plot_label_balance, plot_metrics, plot_objects, summarise
from gmd.schema.drawing import draw_record
from gmd.schema.reader import Dataset, ImageRecord, ShardImages, open_dataset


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


PLOT_FILES = ("label_balance.png", "grasps_per_object.png", "metric_distributions.png")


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
    return summarise(_open(dataset))[0]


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
    summary, grasps = summarise(ds)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = (
        plot_label_balance(Figure(), summary),
        plot_objects(Figure(), summary),
        plot_metrics(Figure(), summary, grasps),
    )
    paths = []
    for name, figure in zip(PLOT_FILES, figures, strict=True):
        # A Figure on its own Agg canvas, not pyplot: no global backend switch in the
        # caller's process (a notebook keeps its own) and nothing left open afterwards.
        FigureCanvasAgg(figure)
        figure.savefig(out_dir / name, dpi=100)
        paths.append(out_dir / name)
    return paths
