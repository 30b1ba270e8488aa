"""The simulated grasp test: image-space grasps on a rendered box, executed in PyBullet."""

import dataclasses

import numpy as np
import pytest

from gmd.schema.conventions import project_grasps, wrap_angle
from gmd.workers.corpus import CorpusEntry
from gmd.workers.grasp_execution import GraspTester, InPlanePose
from gmd.workers.params import JobParams
from gmd.workers.sampling import SamplingParams

# A small image keeps rendering cheap; a pixel is still under 2 mm on the table.
PARAMS = JobParams.of(
    target_size=0.06,  # the box's longest side: it keeps its size
    image_size=320,
)


@pytest.fixture
def tester(write_box, private_cache):
    path = write_box(extents=(0.04, 0.06, 0.05))
    return GraspTester(CorpusEntry("box.stl", str(path)), PARAMS, private_cache)


def short_axis(tester) -> float:
    """World angle across the box's narrow footprint side, at the prepared pose."""
    extents = tester.prepared.mesh.extents
    return 0.0 if extents[0] < extents[1] else np.pi / 2


def image_grasp(tester, view, center, phi):
    """The image-space grasp a dataset would hold for a world grasp across the narrow side."""
    width = min(tester.prepared.mesh.extents[:2])
    projected = project_grasps(
        center[None],
        np.array([phi]),
        np.array([width]),
        tester.params.gripper.finger_width,
        view.intrinsics,
        view.extrinsics,
    )
    return {k: float(projected[k][0]) for k in ("u", "v", "angle", "width_px")}


def assert_same_axis(phi_a, phi_b):
    assert abs(wrap_angle(phi_a - phi_b)) < 1e-6


def test_a_centred_grasp_across_the_narrow_side_given_in_the_image_succeeds(tester):
    view = tester.view()
    assert view.depth.shape == (320, 320)
    center, phi = tester.object_center(), short_axis(tester)
    outcome = tester.execute(view, **image_grasp(tester, view, center, phi))
    assert outcome.success
    # The image grasp comes back as the world grasp it was projected from.
    top = tester.prepared.mesh.bounds[1, 2]
    assert outcome.top == pytest.approx(top, abs=1e-3)
    np.testing.assert_allclose(outcome.center, center, atol=1e-6)
    assert_same_axis(outcome.phi, phi)
    assert outcome.width == pytest.approx(min(tester.prepared.mesh.extents[:2]), abs=1e-6)
    # Closed on the box's narrow side (PyBullet keeps about a millimetre of margin).
    assert outcome.metrics["final_width"] == pytest.approx(outcome.width, abs=0.003)


def test_a_grasp_beside_the_object_sees_the_table_and_fails(tester):
    view = tester.view()
    phi = short_axis(tester)
    # Along the long side, past the box by more than half a finger: the jaws close on air.
    along = np.array([-np.sin(phi), np.cos(phi), 0.0])
    beside = tester.object_center() + (max(tester.prepared.mesh.extents[:2]) / 2 + 0.03) * along
    outcome = tester.execute(view, **image_grasp(tester, view, beside, phi))
    assert not outcome.success
    assert outcome.metrics["contact_points"] == 0
    assert outcome.top == pytest.approx(0.0, abs=1e-3)
    # Nothing under the grasp but the table: the plane sits at the clearance above it.
    assert outcome.center[2] == pytest.approx(PARAMS.sampling.plane_clearance)


def test_after_a_yaw_and_an_offset_the_grasp_at_the_new_image_position_succeeds(tester):
    before = tester.view()
    pose = InPlanePose(yaw=0.7, offset=(0.05, -0.04))
    after = tester.view(pose)
    phi = short_axis(tester) + pose.yaw
    moved = image_grasp(tester, after, tester.object_center(pose), phi)
    # The camera stays put: the object moved in the image.
    stale = image_grasp(tester, before, tester.object_center(), short_axis(tester))
    assert np.hypot(moved["u"] - stale["u"], moved["v"] - stale["v"]) > 20
    outcome = tester.execute(after, **moved)
    assert outcome.success
    np.testing.assert_allclose(outcome.center[:2], [0.05, -0.04], atol=1e-6)
    assert_same_axis(outcome.phi, phi)
    # The grasp read off the old image now closes beside the moved box.
    assert not tester.execute(after, **stale).success


def test_random_poses_and_dataset_cameras_are_reproducible_and_grasped(tester):
    def attempt(seed):
        rng = np.random.default_rng(seed)
        pose = InPlanePose.random(rng, max_offset=0.06)
        view = tester.view(pose, rng)
        return pose, view

    pose, view = attempt(11)
    again_pose, again_view = attempt(11)
    assert again_pose == pose
    np.testing.assert_array_equal(again_view.depth, view.depth)
    assert np.hypot(*pose.offset) <= 0.06
    # A camera inclined off vertical: the back-projection still recovers the grasp.
    assert abs(view.extrinsics[2, 2]) < 1.0 - 1e-6
    center = tester.object_center(pose)
    phi = short_axis(tester) + pose.yaw
    outcome = tester.execute(view, **image_grasp(tester, view, center, phi))
    assert outcome.success
    np.testing.assert_allclose(outcome.center, center, atol=1e-6)
    assert_same_axis(outcome.phi, phi)


def test_the_grasp_plane_lies_the_sampling_depth_below_the_top_seen(tester, private_cache):
    shallow = dataclasses.replace(PARAMS, sampling=SamplingParams(depth=0.02))
    # Same preparation: the cache serves it, and the plane follows the sampling depth.
    shallow_tester = GraspTester(tester.entry, shallow, private_cache)
    view = shallow_tester.view()
    center = shallow_tester.object_center()
    top = shallow_tester.prepared.mesh.bounds[1, 2]
    assert center[2] == pytest.approx(top - 0.02)
    outcome = shallow_tester.execute(view, **image_grasp(shallow_tester, view, center, 0.0))
    assert outcome.center[2] == pytest.approx(top - 0.02, abs=1e-3)
