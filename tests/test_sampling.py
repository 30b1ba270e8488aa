import numpy as np
import pytest

from gmd.workers.gripper import GripperSpec
from gmd.workers.sampling import (
    SamplingParams,
    angle_set,
    grasp_height,
    sample_candidates,
    segments_meet_box,
)

BOUNDS = np.array([[-0.03, -0.02, 0.0], [0.03, 0.02, 0.08]])


def _meets_by_dense_points(starts, ends, box_min, box_max, margin=0.0, n=2001):
    t = np.linspace(0, 1, n)[None, :, None]
    points = starts[:, None, :] + t * (ends - starts)[:, None, :]
    inside = np.all((points >= box_min - margin) & (points <= box_max + margin), axis=2)
    return inside.any(axis=1)


def _assert_exact(got, starts, ends, box_min, box_max):
    # Dense points can step over a segment that only grazes a corner: every segment with a
    # point strictly inside must be kept, and every kept one must come within a point gap.
    gap = np.max(np.linalg.norm(ends - starts, axis=1)) / 2000
    assert np.all(got[_meets_by_dense_points(starts, ends, box_min, box_max)])
    assert np.all(_meets_by_dense_points(starts, ends, box_min, box_max, margin=gap)[got])


def test_angle_set_is_uniform_over_half_turn():
    angles = angle_set(20)
    assert len(angles) == 20
    assert angles[0] == pytest.approx(-np.pi / 2)
    assert np.all(angles < np.pi / 2)
    assert np.allclose(np.diff(angles), np.pi / 20)


def test_candidates_lie_on_grid_with_all_angles():
    params = SamplingParams(grid_step=0.005, n_angles=20)
    candidates = sample_candidates(BOUNDS, GripperSpec(), params)
    xy = candidates.centers[:, :2]
    center = BOUNDS[:, :2].mean(axis=0)
    steps = (xy - center) / params.grid_step
    assert np.allclose(steps, np.round(steps), atol=1e-9)
    # Centres stay inside the box extended by half the opening on each side.
    assert np.all(xy >= BOUNDS[0, :2] - 0.05 - 1e-12)
    assert np.all(xy <= BOUNDS[1, :2] + 0.05 + 1e-12)
    assert set(np.round(candidates.phis, 9)) == set(np.round(angle_set(20), 9))
    # The object's own centre is sampled at every angle.
    at_center = np.all(np.isclose(xy, center), axis=1)
    assert at_center.sum() == 20


def test_kept_exactly_the_segments_that_meet_the_box():
    params = SamplingParams(grid_step=0.01, n_angles=12)
    candidates = sample_candidates(BOUNDS, GripperSpec(), params)
    half = 0.05 * candidates.axes[:, :2]
    xy = candidates.centers[:, :2]
    box_min, box_max = BOUNDS[0, :2], BOUNDS[1, :2]
    assert _meets_by_dense_points(xy - half, xy + half, box_min, box_max, margin=1e-4).all()
    rng = np.random.default_rng(0)
    starts = rng.uniform(-0.08, 0.08, (4000, 2))
    ends = starts + rng.uniform(-0.1, 0.1, (4000, 2))
    got = segments_meet_box(starts, ends, box_min, box_max)
    assert 0.2 < got.mean() < 0.8
    _assert_exact(got, starts, ends, box_min, box_max)


def test_count_grows_with_footprint_and_density():
    small = sample_candidates(BOUNDS, GripperSpec(), SamplingParams())
    large_bounds = BOUNDS * np.array([[2, 2, 1], [2, 2, 1]])
    large = sample_candidates(large_bounds, GripperSpec(), SamplingParams())
    coarse = sample_candidates(BOUNDS, GripperSpec(), SamplingParams(grid_step=0.01))
    assert len(large) > len(small) > len(coarse)
    # Halving the step roughly quadruples the count.
    assert 3.0 < len(small) / len(coarse) < 5.0


def test_grasp_plane_height_is_depth_below_top_clamped_to_reach_and_clearance():
    params = SamplingParams(depth=0.1, plane_clearance=0.015)
    # Fingers 20 cm long reach the paper's depth; the default hand's reach 4 cm.
    long_fingers = GripperSpec(finger_length=0.2)
    assert grasp_height(0.30, params, long_fingers) == pytest.approx(0.20)
    assert grasp_height(0.30, params, GripperSpec()) == pytest.approx(0.26)
    assert grasp_height(0.05, params, GripperSpec()) == pytest.approx(0.015)
    # An 8 cm object: 4 cm below its top, the palm 1 cm above it.
    candidates = sample_candidates(BOUNDS, GripperSpec(), params)
    assert np.allclose(candidates.centers[:, 2], 0.04)


def test_invalid_density_is_refused():
    with pytest.raises(ValueError, match="grid step"):
        SamplingParams(grid_step=0)
    with pytest.raises(ValueError, match="angle"):
        SamplingParams(n_angles=0)


def test_the_fill_in_choice_spreads_over_position_and_angle():
    from gmd.workers.sampling import diverse_subset

    rng = np.random.default_rng(0)
    # A dense 5 mm grid of centres times 20 angles, as a coarse stage passes them.
    xs, ys = np.meshgrid(np.arange(0, 0.05, 0.005), np.arange(0, 0.03, 0.005))
    centers = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.02)])
    phis = np.linspace(-np.pi / 2, np.pi / 2, 20, endpoint=False)
    centers, phis = np.repeat(centers, len(phis), axis=0), np.tile(phis, len(xs.ravel()))
    lever = 0.05

    def closest_pair(chosen):
        c, p = centers[chosen], phis[chosen]
        turn = np.abs(p[:, None] - p[None]) % np.pi
        turn = np.minimum(turn, np.pi - turn)
        d = np.sqrt(((c[:, None] - c[None]) ** 2).sum(-1) + (lever * turn) ** 2)
        return d[np.triu_indices(len(chosen), 1)].min()

    chosen = diverse_subset(centers, phis, 16, lever, rng)
    assert len(set(chosen.tolist())) == 16
    at_random = [closest_pair(rng.choice(len(phis), 16, replace=False)) for _ in range(20)]
    assert closest_pair(chosen) > max(at_random)
    assert np.array_equal(diverse_subset(centers[:5], phis[:5], 16, lever, rng), np.arange(5))
    # An axis turned by pi is the same grasp: of two such copies only one is chosen.
    twins = diverse_subset(
        np.zeros((3, 3)) + [[0, 0, 0], [0, 0, 0], [0.02, 0, 0]],
        np.array([0.3, 0.3 - np.pi, 0.3]),
        2,
        lever,
        np.random.default_rng(1),
    )
    assert 2 in twins
    # Even coverage, not the outermost grasps first (farthest-point sampling's habit): the
    # chosen grasps lie as far from the centre as the grasps do on average.
    spread = [
        np.linalg.norm(
            centers[diverse_subset(centers, phis, 16, lever, rng)] - centers.mean(0), axis=1
        ).mean()
        for _ in range(10)
    ]
    population = np.linalg.norm(centers - centers.mean(0), axis=1).mean()
    assert 0.8 * population < np.mean(spread) < 1.2 * population
