"""The rectangle ("Jaccard") metric of the paper's §5.2 for image-space grasp predictions.

A predicted grasp is correct when some ground-truth positive rectangle lies within 30
degrees of its axis and overlaps it with an intersection over union above 0.25.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import shapely

from gmd.schema.conventions import grasp_corners

ANGLE_TOLERANCE = float(np.deg2rad(30.0))  # radians; a match differs by strictly less
IOU_THRESHOLD = 0.25  # a match overlaps by strictly more

GraspsLike = Any
"""Image-space grasps, in either of two forms.

- An object with the attributes of ``gmd.schema.grasps.PlanarGrasps``: ``center`` (n, 2)
  pixels (u, v), ``angle`` (n,) radians from +u towards +v, ``width`` (n,) pixels along the
  axis, ``jaw`` (n,) pixels across it, and optionally ``labels`` (n,) (1 = positive).
- A mapping (a dict, a grasps.parquet table or DataFrame, ``project_grasps``'s result) with
  the columns ``u``, ``v``, ``angle``, ``width_px``, ``jaw_px``, each (n,) or a scalar, and
  optionally ``label``.
"""


def _grasp_arrays(grasps: GraspsLike) -> dict[str, np.ndarray]:
    """The five (n,) float64 columns of ``grasps`` plus ``label`` (n,) int8 or None."""
    if hasattr(grasps, "center"):
        center = np.asarray(grasps.center, np.float64).reshape(-1, 2)
        columns = {
            "u": center[:, 0],
            "v": center[:, 1],
            "angle": grasps.angle,
            "width_px": grasps.width,
            "jaw_px": grasps.jaw,
        }
        labels = getattr(grasps, "labels", None)
    else:
        columns = {key: grasps[key] for key in ("u", "v", "angle", "width_px", "jaw_px")}
        labels = grasps["label"] if _has_column(grasps, "label") else None
    arrays = {key: np.atleast_1d(np.asarray(value, np.float64)) for key, value in columns.items()}
    if len({len(a) for a in arrays.values()}) != 1:
        raise ValueError(
            f"grasp columns differ in length: { {k: len(a) for k, a in arrays.items()} }"
        )
    arrays["label"] = None if labels is None else np.atleast_1d(np.asarray(labels, np.int8))
    return arrays


def _has_column(grasps: Any, name: str) -> bool:
    names = getattr(grasps, "column_names", None)  # a pyarrow Table's `in` looks at rows
    if names is not None:
        return name in names
    try:
        return name in grasps
    except TypeError:
        return False


def _positives(grasps: GraspsLike) -> dict[str, np.ndarray]:
    """The columns of ``grasps``, restricted to label 1 where the grasps carry labels."""
    arrays = _grasp_arrays(grasps)
    labels = arrays.pop("label")
    if labels is None:
        return arrays
    return {key: values[labels == 1] for key, values in arrays.items()}


def _corners(arrays: dict[str, np.ndarray]) -> np.ndarray:
    return grasp_corners(
        arrays["u"], arrays["v"], arrays["angle"], arrays["width_px"], arrays["jaw_px"]
    )


def rectangle_iou(a_corners: np.ndarray, b_corners: np.ndarray) -> np.ndarray:
    """Exact intersection over union of convex quadrilaterals (grasp rectangles).

    Parameters
    ----------
    a_corners, b_corners : (..., 4, 2) float64, pixels, corners in order around each
        rectangle (``gmd.schema.conventions.grasp_corners`` makes them); the leading shapes
        broadcast against each other, so (m, 1, 4, 2) against (n, 4, 2) gives all pairs

    Returns
    -------
    iou : (...) float64 in [0, 1], the broadcast leading shape; 0 where both areas are 0.
        Higher is more overlap.
    """
    a = shapely.polygons(np.asarray(a_corners, np.float64))
    b = shapely.polygons(np.asarray(b_corners, np.float64))
    intersection = shapely.area(shapely.intersection(a, b))
    union = shapely.area(a) + shapely.area(b) - intersection
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, intersection / union, 0.0)


def axis_angle_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between grasp axes, which have no direction: the difference modulo pi.

    Parameters
    ----------
    a, b : (...) float64, radians; broadcast against each other

    Returns
    -------
    difference : (...) float64, radians in [0, pi/2]; 89 and -89 degrees differ by 2
    """
    difference = np.subtract(a, b, dtype=np.float64)
    # Subtracting the nearest multiple of pi (rather than wrap_angle's shift by pi/2 and
    # back) leaves a difference that needs no wrap exact, so the strict 30 degree test
    # rejects exactly 30 degrees.
    return np.abs(difference - np.pi * np.round(difference / np.pi))


def match_matrix(
    predicted: GraspsLike,
    truths: GraspsLike,
    angle_tolerance: float = ANGLE_TOLERANCE,
    iou_threshold: float = IOU_THRESHOLD,
) -> np.ndarray:
    """Which predicted grasps match which ground-truth grasps by the rectangle metric.

    Parameters
    ----------
    predicted : GraspsLike, m grasps of one image
    truths : GraspsLike, the image's ground truth; where it carries labels only the
        positives (label 1) count
    angle_tolerance : float, radians; a match differs in axis angle by strictly less
    iou_threshold : float; a match has rectangle IoU strictly above it

    Returns
    -------
    matches : (m, n) bool, n the number of positive truths
    """
    guess = _grasp_arrays(predicted)
    truth = _positives(truths)
    angles = axis_angle_difference(guess["angle"][:, None], truth["angle"][None, :])
    iou = rectangle_iou(_corners(guess)[:, None], _corners(truth)[None, :])
    return (angles < angle_tolerance) & (iou > iou_threshold)


def grasp_matches(
    predicted: GraspsLike,
    truths: GraspsLike,
    angle_tolerance: float = ANGLE_TOLERANCE,
    iou_threshold: float = IOU_THRESHOLD,
) -> bool:
    """Whether one predicted grasp is correct: some positive truth lies within
    ``angle_tolerance`` of its axis and overlaps it with IoU above ``iou_threshold``.

    Parameters
    ----------
    predicted : GraspsLike holding exactly one grasp (scalars in a mapping are fine)
    truths : GraspsLike, n ground-truth grasps of the same image; where they carry labels
        only the positives count; none at all means no match
    angle_tolerance : float, radians, default 30 degrees (strict: difference < tolerance)
    iou_threshold : float, default 0.25 (strict: IoU > threshold)

    Returns
    -------
    matches : bool
    """
    matches = match_matrix(predicted, truths, angle_tolerance, iou_threshold)
    if matches.shape[0] != 1:
        raise ValueError(f"grasp_matches takes one predicted grasp, got {matches.shape[0]}")
    return bool(matches.any())


def jaccard_accuracy(
    predictions: Sequence[GraspsLike],
    truths_per_image: Sequence[GraspsLike],
    angle_tolerance: float = ANGLE_TOLERANCE,
    iou_threshold: float = IOU_THRESHOLD,
) -> float:
    """Share of images whose top prediction is correct by the rectangle metric.

    Parameters
    ----------
    predictions : one GraspsLike per image, ranked best first; only the first grasp of
        each counts, and an image without predictions counts as a miss
    truths_per_image : one GraspsLike per image, its ground truth (positives only where
        labelled); an image without positive truths counts as a miss
    angle_tolerance : float, radians, default 30 degrees
    iou_threshold : float, default 0.25

    Returns
    -------
    accuracy : float in [0, 1], higher is better
    """
    if len(predictions) != len(truths_per_image):
        raise ValueError(
            f"{len(predictions)} images of predictions but {len(truths_per_image)} of truths"
        )
    if not predictions:
        raise ValueError("the Jaccard accuracy of no images is undefined")
    correct = 0
    for predicted, truths in zip(predictions, truths_per_image, strict=True):
        top = {k: v[:1] for k, v in _grasp_arrays(predicted).items() if v is not None}
        if len(top["u"]):
            correct += bool(match_matrix(top, truths, angle_tolerance, iou_threshold).any())
    return correct / len(predictions)
