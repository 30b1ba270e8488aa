"""The rectangle (Jaccard) metric of §5.2 on rectangle pairs whose overlap is known in closed
form."""

import numpy as np
import pyarrow as pa
import pytest

from gmd.schema.conventions import grasp_corners
from gmd.schema.evaluation import (
    axis_angle_difference,
    grasp_matches,
    jaccard_accuracy,
    match_matrix,
    rectangle_iou,
)
from gmd.schema.grasps import PlanarGrasps

WIDTH, JAW = 60.0, 20.0  # px, a typical opening and jaw size
CENTER = (120.0, 80.0)


def grasp(u=CENTER[0], v=CENTER[1], angle_deg=0.0, width=WIDTH, jaw=JAW):
    return {"u": u, "v": v, "angle": np.deg2rad(angle_deg), "width_px": width, "jaw_px": jaw}


def corners(g):
    return grasp_corners(
        np.atleast_1d(g["u"]),
        np.atleast_1d(g["v"]),
        np.atleast_1d(g["angle"]),
        np.atleast_1d(g["width_px"]),
        np.atleast_1d(g["jaw_px"]),
    )


def iou(a, b):
    return float(rectangle_iou(corners(a), corners(b))[0])


def test_identical_rectangles_overlap_fully_and_match():
    g = grasp(angle_deg=37.0)
    assert iou(g, g) == pytest.approx(1.0)
    assert grasp_matches(g, g)


@pytest.mark.parametrize("theta_deg", [5.0, 20.0, 30.0, 45.0, 70.0])
def test_a_unit_square_rotated_about_its_centre_overlaps_itself_as_the_closed_form_says(
    theta_deg,
):
    theta = np.deg2rad(theta_deg)
    square = {"u": 0.0, "v": 0.0, "width_px": 1.0, "jaw_px": 1.0}
    # The rotated square cuts a right triangle with legs h cos(theta), h sin(theta) and
    # hypotenuse h off each corner, and the four cuts fill a side: h (1 + cos + sin) = 1.
    h = 1.0 / (1.0 + np.cos(theta) + np.sin(theta))
    area = 1.0 - h**2 * np.sin(2 * theta)
    expected = area / (2.0 - area)
    got = iou({**square, "angle": 0.0}, {**square, "angle": theta})
    assert got == pytest.approx(expected, rel=1e-9)
    assert got < 1.0


@pytest.mark.parametrize("fraction", [0.1, 0.3, 0.5, 0.8])
def test_a_shift_along_the_axis_by_d_gives_iou_w_minus_d_over_w_plus_d(fraction):
    shift = fraction * WIDTH
    # Along the axis, whichever way the axis points in the image.
    angle = np.deg2rad(-25.0)
    moved = grasp(
        u=CENTER[0] + shift * np.cos(angle), v=CENTER[1] + shift * np.sin(angle), angle_deg=-25.0
    )
    assert iou(grasp(angle_deg=-25.0), moved) == pytest.approx(
        (WIDTH - shift) / (WIDTH + shift), rel=1e-9
    )


def test_the_iou_threshold_is_crossed_where_the_shift_reaches_three_fifths_of_the_width():
    # (w - d) / (w + d) > 0.25 exactly when d < 0.6 w.
    truth = grasp()
    near = grasp(u=CENTER[0] + 0.59 * WIDTH)
    far = grasp(u=CENTER[0] + 0.61 * WIDTH)
    assert iou(truth, near) > 0.25 > iou(truth, far)
    assert grasp_matches(near, truth)
    assert not grasp_matches(far, truth)


def test_a_rectangle_rotated_29_degrees_matches_and_31_degrees_does_not_on_angle_alone():
    truth = grasp(angle_deg=10.0)
    within, beyond = grasp(angle_deg=39.0), grasp(angle_deg=41.0)
    # Both still overlap the truth well beyond the threshold: the angle decides.
    assert iou(truth, within) > 0.25 and iou(truth, beyond) > 0.25
    assert grasp_matches(within, truth)
    assert not grasp_matches(beyond, truth)
    # Either side of the truth: the difference has no sign.
    assert grasp_matches(grasp(angle_deg=-19.0), truth)
    assert not grasp_matches(grasp(angle_deg=-21.0), truth)


def test_axes_89_and_minus_89_degrees_apart_differ_by_2_degrees_and_match():
    assert axis_angle_difference(np.deg2rad(89.0), np.deg2rad(-89.0)) == pytest.approx(
        np.deg2rad(2.0)
    )
    assert grasp_matches(grasp(angle_deg=89.0), grasp(angle_deg=-89.0))
    # Without the wrap 60 and -60 degrees would be 120 apart; as axes they are 60 apart.
    assert axis_angle_difference(np.deg2rad(60.0), np.deg2rad(-60.0)) == pytest.approx(
        np.deg2rad(60.0)
    )
    assert not grasp_matches(grasp(angle_deg=60.0), grasp(angle_deg=-60.0))


def test_a_prediction_matches_when_any_truth_does_and_negatives_do_not_count():
    predicted = grasp(angle_deg=5.0)
    far_away = grasp(u=400.0)
    truths = PlanarGrasps.from_arrays(
        [400.0, CENTER[0], CENTER[0]],
        [CENTER[1]] * 3,
        np.deg2rad([5.0, 80.0, 0.0]),
        [WIDTH] * 3,
        [JAW] * 3,
        labels=[1, 1, 1],
    )
    assert grasp_matches(predicted, truths)
    assert match_matrix(predicted, truths).tolist() == [[False, False, True]]
    # The only matching rectangle labelled negative: the rest do not match.
    negatives = PlanarGrasps(truths.packed, labels=[1, 1, 0])
    assert not grasp_matches(predicted, negatives)
    assert not grasp_matches(far_away, truths[[1, 2]])
    # The same truths as grasps.parquet rows.
    table = pa.table(
        {
            "u": truths.center[:, 0],
            "v": truths.center[:, 1],
            "angle": truths.angle,
            "width_px": truths.width,
            "jaw_px": truths.jaw,
            "label": pa.array([1, 1, 0], pa.int8()),
        }
    )
    assert not grasp_matches(predicted, table)
    assert grasp_matches(grasp(angle_deg=75.0), table)


def test_grasp_matches_refuses_several_predictions():
    two = PlanarGrasps.from_arrays([1.0, 2.0], [1.0, 2.0], [0.0, 0.0], [5.0, 5.0], [2.0, 2.0])
    with pytest.raises(ValueError, match="one predicted grasp"):
        grasp_matches(two, grasp())


def test_jaccard_accuracy_scores_only_each_images_top_prediction():
    truth = grasp(angle_deg=20.0)
    good, wrong_angle = grasp(angle_deg=30.0), grasp(angle_deg=80.0)

    def ranked(*grasps):
        return PlanarGrasps.from_arrays(
            [g["u"] for g in grasps],
            [g["v"] for g in grasps],
            [g["angle"] for g in grasps],
            [g["width_px"] for g in grasps],
            [g["jaw_px"] for g in grasps],
        )

    no_truths = PlanarGrasps.from_arrays([], [], [], [], [])
    predictions = [
        ranked(good, wrong_angle),  # top is right
        ranked(wrong_angle, good),  # only the second is right: a miss
        ranked(good),  # right against the second of two truths
        ranked(good),  # the image has no positive truth: a miss
        ranked(),  # no prediction at all: a miss
    ]
    truths = [
        truth,
        truth,
        ranked(grasp(u=10.0), truth),
        no_truths,
        truth,
    ]
    assert jaccard_accuracy(predictions, truths) == pytest.approx(2 / 5)
    assert jaccard_accuracy(predictions[:1], truths[:1]) == 1.0
    with pytest.raises(ValueError, match="images"):
        jaccard_accuracy(predictions, truths[:2])


def test_the_thresholds_are_strict():
    # Exactly 30 degrees apart is not "less than 30 degrees".
    assert not grasp_matches(grasp(angle_deg=30.0), grasp(angle_deg=0.0))
    assert grasp_matches(grasp(angle_deg=30.0), grasp(angle_deg=0.0), np.deg2rad(30.001))
    # A shift of a quarter of the width: IoU (w - d) / (w + d) = 3/5.
    shifted = grasp(u=CENTER[0] + WIDTH / 4)
    assert iou(grasp(), shifted) == pytest.approx(0.6)
    assert not grasp_matches(shifted, grasp(), iou_threshold=iou(grasp(), shifted))
    assert grasp_matches(shifted, grasp(), iou_threshold=iou(grasp(), shifted) - 1e-9)
