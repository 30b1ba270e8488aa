"""How dense a dataset is, as a detector sees it (``gmd stats DATASET``): positives per object
and per image, the share of images with at least one and at least five positives, and how
much of each object's outline its positives cover.

A grasp is one row of grasps.parquet per image it is seen in: per image, every row counts;
per object, distinct grasps (``object_id``, ``candidate_id``) count. Coverage is the share of
an image's object pixels (``object_mask``: higher than the table) inside the union of its
positives' full rectangles (opening by jaw size, the rectangles a Cornell or Jacquard
annotation draws); an image whose object covers no pixel has no coverage (None).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow.compute as pc

from gmd.schema.export import object_mask
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.loader import grasp_targets
from gmd.schema.reader import Dataset

# Thresholds of the shares of images reported: with a positive at all, and with as many
# as a Cornell image holds on average (about 5.8).
IMAGE_THRESHOLDS = (1, 5)
# Bins of the quality histogram, over [0, 1].
QUALITY_BINS = 10


def image_coverage(depth, intrinsics, extrinsics, rows) -> float | None:
    """The share of the image's object pixels inside the union of its positives'
    rectangles; None where the object covers no pixel."""
    mask = object_mask(depth, intrinsics, extrinsics)
    if not mask.any():
        return None
    grasps = PlanarGrasps.from_table(rows).positives
    if len(grasps) == 0:
        return 0.0
    # Unit quality, the whole opening painted: the painted pixels are the rectangles' union.
    unit = PlanarGrasps.from_arrays(
        grasps.center[:, 0], grasps.center[:, 1], grasps.angle, grasps.width, grasps.jaw
    )
    painted = grasp_targets(unit, depth.shape, shrink=1.0)["quality"] > 0
    return float((painted & mask).sum() / mask.sum())


def dataset_stats(ds: Dataset) -> dict[str, Any]:
    """The density of ``ds`` (module docstring): per object, per image, coverage and the
    ``quality`` histogram (None in datasets without a ``quality`` column)."""
    per_image, coverage, image_objects = [], [], []
    for shard_id in ds.shard_ids:
        images = ds.shard_images(shard_id)
        for image_id in range(len(images)):
            record = images.record(image_id)
            labels = record.grasps.column("label").to_numpy()
            per_image.append(int(labels.sum()))
            image_objects.append(record.object_id)
            coverage.append(
                image_coverage(record.depth, record.intrinsics, record.extrinsics, record.grasps)
            )
    grasps = ds.grasps()
    objects = ds.objects()
    ok = pc.equal(objects.column("status"), "ok")
    ok_objects = objects.filter(ok).column("object_id").to_pylist()
    distinct = set(_pairs(grasps.filter(pc.equal(grasps.column("label"), 1))))
    per_object = dict.fromkeys(ok_objects, 0)
    for object_id, _ in distinct:
        per_object[object_id] = per_object.get(object_id, 0) + 1
    counts = np.array(list(per_object.values()), np.int64)
    in_image = np.array(per_image, np.int64)
    measured = np.array([c for c in coverage if c is not None], np.float64)
    return {
        "objects": len(per_object),
        "images": len(in_image),
        "positives": int(counts.sum()),
        "negatives": len(set(_pairs(grasps.filter(pc.equal(grasps.column("label"), 0))))),
        "positives_per_object": _spread(counts),
        "objects_without_positive": int((counts == 0).sum()),
        "positives_per_image": _spread(in_image),
        "share_of_images_with": {
            f"at_least_{k}": _share(in_image >= k, len(in_image)) for k in IMAGE_THRESHOLDS
        },
        "coverage": _spread(measured),
        "images_without_object_pixels": int(sum(c is None for c in coverage)),
        "quality_histogram": _quality_histogram(grasps),
        "per_object": per_object,
    }


def _pairs(table) -> list[tuple[str, int]]:
    """(object_id, candidate_id) of each row: a grasp's identity across its images."""
    return list(
        zip(
            table.column("object_id").to_pylist(),
            table.column("candidate_id").to_pylist(),
            strict=True,
        )
    )


def _spread(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"mean": None, "median": None, "min": None, "max": None}
    return {
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


def _share(flags: np.ndarray, n: int) -> float | None:
    return float(flags.sum() / n) if n else None


def _quality_histogram(grasps) -> dict[str, list] | None:
    if "quality" not in grasps.column_names:
        return None
    values = grasps.column("quality").to_numpy(zero_copy_only=False).astype(np.float64)
    counts, edges = np.histogram(values[np.isfinite(values)], QUALITY_BINS, range=(0.0, 1.0))
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def plot_stats(stats: dict[str, Any], figure) -> None:
    """Positives per object and the coverage summary on a matplotlib ``figure``."""
    left, right = figure.subplots(1, 2)
    counts = list(stats["per_object"].values())
    most = max(counts, default=0)
    # One bar per count while they fit, else 30 bins.
    bins = np.arange(most + 2) - 0.5 if most < 30 else 30
    left.hist(counts, bins=bins, color="#2a9d3f", rwidth=0.9)
    left.set_xlabel("distinct positives per object")
    left.set_ylabel("objects")
    shares = stats["share_of_images_with"]
    names = list(shares)
    right.bar(names, [shares[n] or 0.0 for n in names], color="#2a9d3f")
    right.set_ylim(0, 1)
    right.set_ylabel("share of images")
    coverage = stats["coverage"]["median"]
    right.set_title(
        "median coverage "
        + ("n/a" if coverage is None else f"{100 * coverage:.0f} % of the object's pixels")
    )
    figure.tight_layout()
