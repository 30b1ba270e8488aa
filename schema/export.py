"""Exporters to the Jacquard and Cornell layouts, so GG-CNN and GR-ConvNet read our data as is.

Images are resampled onto the layout's canvas (scaled to fit, centred, padded with depth 0 =
no hit) and the grasps transformed with them; docs/export.md writes the layouts out.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from gmd.schema.drawing import depth_to_gray
from gmd.schema.files import staged
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.reader import open_dataset

FORMATS = ("jacquard", "cornell")
# (width, height) of the canvas each format's public loaders assume: GR-ConvNet's and
# GG-CNN's Jacquard readers scale grasps by output_size / 1024; their Cornell readers clamp
# the 224 px crop to a 640 x 480 frame.
DEFAULT_SIZES = {"jacquard": (1024, 1024), "cornell": (640, 480)}
# A pixel whose back-projected world point lies higher than this above the table top is an
# object pixel in <id>_mask.png: well above float32 depth noise at 0.5-1 m, below any object.
MASK_HEIGHT = 0.002
INDEX_FIELDS = (
    "folder",
    "file_id",
    "shard_id",
    "image_id",
    "object_id",
    "scene_id",
    "positives",
    "negatives",
    "scale",
    "offset_u",
    "offset_v",
    "source_width",
    "source_height",
)


def parse_size(size: int | tuple[int, int] | str | None, fmt: str) -> tuple[int, int] | None:
    """The canvas of an export as (width, height) pixels, or None to keep the native size.

    Parameters
    ----------
    size : an int (a square side), a (width, height) pair, a string ``"1024"``,
        ``"640x480"``, ``"native"`` or ``"default"``, or None (native)
    fmt : ``"jacquard"`` or ``"cornell"``; ``"default"`` means its entry of DEFAULT_SIZES
    """
    if isinstance(size, str):
        text = size.strip().lower()
        if text == "default":
            return DEFAULT_SIZES[fmt]
        if text in ("native", "none"):
            return None
        match = re.fullmatch(r"(\d+)(?:x(\d+))?", text)
        if not match:
            raise ValueError(f"size {size!r} is not N, WxH, 'native' or 'default'")
        width = int(match.group(1))
        size = (width, int(match.group(2) or width))
    if size is None:
        return None
    width, height = (size, size) if isinstance(size, int | np.integer) else size
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"size {size!r} must be positive")
    return int(width), int(height)


def fit_transform(
    shape: tuple[int, int], size: tuple[int, int] | None
) -> tuple[float, tuple[float, float]]:
    """Scale and offset that fit an image into a canvas, centred, keeping its aspect.

    Parameters
    ----------
    shape : (height, width) of the source image, pixels
    size : (width, height) of the canvas, pixels, or None for the identity

    Returns
    -------
    scale : float, canvas pixels per source pixel
    offset : (2,) float, pixels (u, v): a source point at pixel coordinate p (pixel centres
        at integers) lands at ``(p + 0.5) * scale - 0.5 + offset``, as
        ``PlanarGrasps.transformed`` takes it
    """
    height, width = shape
    if size is None:
        return 1.0, (0.0, 0.0)
    scale = min(size[0] / width, size[1] / height)
    return scale, ((size[0] - width * scale) / 2, (size[1] - height * scale) / 2)


def resample(
    image: np.ndarray, scale: float, offset: tuple[float, float], size: tuple[int, int]
) -> np.ndarray:
    """Resample an image in which 0 means empty (depth: no hit) onto a canvas.

    Bilinear where all four source neighbours are non-zero, nearest neighbour where any is
    zero, so no value is invented between an object and a hole; canvas pixels outside the
    source image are 0.

    Parameters
    ----------
    image : (h, w) float or integer array; 0 = empty
    scale, offset : as ``fit_transform`` returns them
    size : (width, height) of the canvas, pixels

    Returns
    -------
    resampled : (height, width) float64
    """
    height, width = image.shape
    values = np.asarray(image, np.float64)

    def axis(n_out: int, n_in: int, shift: float):
        # Source pixel coordinate of each canvas pixel centre (the inverse of fit_transform).
        source = (np.arange(n_out) - shift + 0.5) / scale - 0.5
        inside = (source >= -0.5) & (source < n_in - 0.5)
        low = np.clip(np.floor(source), 0, n_in - 1).astype(np.intp)
        high = np.minimum(low + 1, n_in - 1)
        fraction = np.clip(source - low, 0.0, 1.0)
        nearest = np.clip(np.floor(source + 0.5), 0, n_in - 1).astype(np.intp)
        return inside, low, high, fraction, nearest

    in_u, u0, u1, fu, un = axis(size[0], width, offset[0])
    in_v, v0, v1, fv, vn = axis(size[1], height, offset[1])
    # The map is separable (scale and shift), so each neighbour is an outer-product gather.
    d00, d01 = values[np.ix_(v0, u0)], values[np.ix_(v0, u1)]
    d10, d11 = values[np.ix_(v1, u0)], values[np.ix_(v1, u1)]
    fu, fv = fu[None, :], fv[:, None]
    bilinear = (d00 * (1 - fu) + d01 * fu) * (1 - fv) + (d10 * (1 - fu) + d11 * fu) * fv
    full = (d00 != 0) & (d01 != 0) & (d10 != 0) & (d11 != 0)
    out = np.where(full, bilinear, values[np.ix_(vn, un)])
    out[~in_v, :] = 0
    out[:, ~in_u] = 0
    return out


def resampled_intrinsics(
    intrinsics: np.ndarray, scale: float, offset: tuple[float, float]
) -> np.ndarray:
    """(3, 3) float64 intrinsics of the resampled image, pixels (same pixel-centre rule)."""
    warp = np.array(
        [
            [scale, 0.0, 0.5 * scale - 0.5 + offset[0]],
            [0.0, scale, 0.5 * scale - 0.5 + offset[1]],
            [0.0, 0.0, 1.0],
        ]
    )
    return warp @ np.asarray(intrinsics, np.float64)


def object_mask(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    min_height: float = MASK_HEIGHT,
) -> np.ndarray:
    """Pixels that see a world point higher than ``min_height`` above the table (z = 0).

    Parameters
    ----------
    depth : (h, w) float, metres along the camera z axis, 0 = no hit (never object)
    intrinsics : (3, 3) float64, pixels, of this image
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention
    min_height : float, metres

    Returns
    -------
    mask : (h, w) bool
    """
    height, width = depth.shape
    rows, cols = np.indices((height, width), dtype=np.float64)
    rays = np.stack([cols, rows, np.ones_like(cols)], axis=-1) @ np.linalg.inv(intrinsics).T
    rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
    # World z of camera point p is the third row of R^T applied to (p - t): R's third column.
    up = rotation[:, 2]
    z = depth * (rays @ up) - translation @ up
    return (depth > 0) & (z > min_height)


def safe_folder(object_id: str) -> str:
    """A folder name for an object: its id's letters and digits joined by '-', and a hash.

    Only [A-Za-z0-9-]: no '_' (Jacquard file ids are ``<k>_<folder>``, split on '_') and no
    '.' (GR-ConvNet derives file names by replacing 'grasps.txt' anywhere in the path); the
    hash keeps ids that differ only in punctuation apart. index.csv maps it back.
    """
    readable = re.sub(r"[^A-Za-z0-9]+", "-", object_id).strip("-")[:60] or "object"
    return f"{readable}-{hashlib.sha256(object_id.encode()).hexdigest()[:8]}"


def _write_depth(path: Path, depth: np.ndarray) -> None:
    # A float32 array gives Pillow's mode 'F': a 32-bit IEEE float TIFF, which imageio (what
    # GR-ConvNet reads with) and tifffile both return as float32.
    Image.fromarray(np.ascontiguousarray(depth, np.float32)).save(path)


def _write_png(path: Path, pixels: np.ndarray) -> None:
    Image.fromarray(np.ascontiguousarray(pixels, np.uint8)).save(path)


def _write_lines(path: Path, lines: list[str]) -> None:
    # Every line ends in '\n', the last one too: GR-ConvNet's Jacquard reader drops each
    # line's last character (line[:-1]) before splitting it.
    path.write_text("".join(f"{line}\n" for line in lines), newline="\n")


def _empty_output(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not an empty directory; choose another OUT")


def export_dataset(
    dataset_url: str,
    fmt: str,
    out: str | os.PathLike,
    size: int | tuple[int, int] | str | None = "default",
    *,
    mask_height: float = MASK_HEIGHT,
    skip_empty: bool = True,
    storage_options: dict[str, Any] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Write a dataset in the Jacquard or Cornell layout under ``out`` (docs/export.md).

    Parameters
    ----------
    dataset_url : local path or fsspec URL of a committed GMD dataset
    fmt : ``"jacquard"`` or ``"cornell"``
    out : local directory; must not exist, or be empty. The export is written beside it
        and renamed into place at the end, so a failed export leaves nothing half-written.
    size : canvas (``parse_size``): by default 1024 x 1024 for Jacquard and 640 x 480 for
        Cornell, what the public loaders assume; None or ``"native"`` keeps each image's size
    mask_height : metres above the table that make a pixel an object pixel (Jacquard mask)
    skip_empty : leave out images without a positive grasp; GR-ConvNet's Cornell loader
        fails on an empty ``cpos.txt`` and Jacquard's scoring counts such an image as a miss
    storage_options : passed to fsspec to open the dataset
    progress : show a progress bar (tqdm)

    Returns
    -------
    summary : dict with ``format``, ``out``, ``size`` ([width, height] or None),
        ``images`` (written), ``skipped_images``, ``folders``, ``grasps`` (rectangles
        written), ``positives``, ``negatives`` (written to Cornell's cneg files; Jacquard
        keeps positives only), ``dataset_id``, ``mask_height_m`` and ``index`` (the index
        file's name); also written to ``export.json``

    Raises
    ------
    ValueError
        for an unknown format or size.
    FileExistsError
        when ``out`` exists and is not an empty directory.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    canvas = parse_size(size, fmt)
    out = Path(out)
    _empty_output(out)
    dataset = open_dataset(dataset_url, storage_options)
    # The check above fails early, before the work; the rename refuses an OUT that someone
    # has written to meanwhile.
    with staged(out) as temp:
        summary = _export(dataset, fmt, temp, canvas, mask_height, skip_empty, progress)
        summary["out"] = str(out)
        (temp / "export.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _export(dataset, fmt, root, canvas, mask_height, skip_empty, progress) -> dict[str, Any]:
    records = dataset.iter_images()
    if progress:
        from tqdm import tqdm

        records = tqdm(records, total=len(dataset), desc=f"export {fmt}", unit="image")
    rows: list[dict[str, Any]] = []
    views: dict[str, int] = {}  # images seen per object (or scene): Jacquard's k
    skipped = 0
    for record in records:
        # A scene's views are one "object" of Jacquard's: a folder of their own.
        subject = record.scene_id or record.object_id
        k = views.get(subject, 0)
        views[subject] = k + 1
        scale, offset = fit_transform(record.depth.shape, canvas)
        grasps = PlanarGrasps.from_table(record.grasps)
        if grasps.labels is None:
            raise ValueError(f"{dataset.url}: grasps.parquet has no label column")
        grasps = grasps.transformed(scale, offset)
        positives, negatives = grasps[grasps.labels == 1], grasps[grasps.labels == 0]
        if skip_empty and not len(positives):
            skipped += 1
            continue
        height, width = record.depth.shape
        target = canvas or (width, height)
        depth = resample(record.depth, scale, offset, target).astype(np.float32)
        # Shaded from the native depth (its border fits the table plane), then resampled.
        gray = np.rint(resample(depth_to_gray(record.depth), scale, offset, target))
        rgb = np.repeat(gray.astype(np.uint8)[..., None], 3, axis=-1)
        if fmt == "jacquard":
            folder = safe_folder(subject)
            file_id = f"{k}_{folder}"
            directory = root / folder
            directory.mkdir(exist_ok=True)
            if record.instance is not None:  # a scene: every object its mask shows
                mask = resample(record.instance > 0, scale, offset, target) > 0
            else:
                mask = object_mask(
                    depth,
                    resampled_intrinsics(record.intrinsics, scale, offset),
                    record.extrinsics,
                    mask_height,
                )
            _write_depth(directory / f"{file_id}_perfect_depth.tiff", depth)
            _write_png(directory / f"{file_id}_RGB.png", rgb)
            _write_png(directory / f"{file_id}_mask.png", mask.astype(np.uint8) * 255)
            _write_lines(directory / f"{file_id}_grasps.txt", positives.to_jacquard_lines())
            written_negatives = 0
        else:
            # Cornell numbering: folder NN holds pcdNN00..pcdNN99, from 01.
            number = 100 + len(rows)
            folder = f"{number // 100:02d}"
            file_id = f"pcd{number:04d}"
            directory = root / folder
            directory.mkdir(exist_ok=True)
            _write_depth(directory / f"{file_id}d.tiff", depth)
            _write_png(directory / f"{file_id}r.png", rgb)
            _write_lines(directory / f"{file_id}cpos.txt", positives.to_cornell_lines())
            _write_lines(directory / f"{file_id}cneg.txt", negatives.to_cornell_lines())
            written_negatives = len(negatives)
        rows.append(
            {
                "folder": folder,
                "file_id": file_id,
                "shard_id": record.shard_id,
                "image_id": record.image_id,
                "object_id": record.object_id,
                "scene_id": record.scene_id or "",
                "positives": len(positives),
                "negatives": written_negatives,
                "scale": repr(float(scale)),
                "offset_u": repr(float(offset[0])),
                "offset_v": repr(float(offset[1])),
                "source_width": width,
                "source_height": height,
            }
        )
    with open(root / "index.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=INDEX_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    n_positive = sum(row["positives"] for row in rows)
    n_negative = sum(row["negatives"] for row in rows)
    return {
        "format": fmt,
        "dataset_id": dataset.manifest.get("dataset_id"),
        "size": list(canvas) if canvas else None,
        "images": len(rows),
        "skipped_images": skipped,
        "folders": len({row["folder"] for row in rows}),
        "grasps": n_positive + n_negative,
        "positives": n_positive,
        "negatives": n_negative,
        "mask_height_m": mask_height if fmt == "jacquard" else None,
        "index": "index.csv",
    }
