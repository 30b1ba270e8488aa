import numpy as np
import pytest

from gmd.workers.contacts import compute_contacts, ray_backend
from gmd.workers.gripper import GripperSpec
from gmd.workers.sampling import Candidates

from .conftest import box_on_table

SIZE = (0.04, 0.06, 0.05)
Z = 0.02


def _at_center(phis, offset=(0.0, 0.0)):
    phis = np.asarray(phis, dtype=float)
    centers = np.tile([offset[0], offset[1], Z], (len(phis), 1))
    return Candidates(centers=centers, phis=phis)


def test_embree_backend_is_active():
    assert ray_backend(box_on_table(SIZE)) == "embree"


def test_width_equals_the_side_it_closes_on():
    result = compute_contacts(box_on_table(SIZE), _at_center([0.0, -np.pi / 2]), GripperSpec())
    m = result.metrics
    assert m["contact_found"].tolist() == [1.0, 1.0]
    assert m["grasp_width"] == pytest.approx([0.04, 0.06], abs=1e-6)
    assert m["width_margin"] == pytest.approx([0.06, 0.04], abs=1e-6)
    assert m["antipodal_angle"] == pytest.approx([0.0, 0.0], abs=1e-6)


def test_contacts_lie_on_the_surface():
    phis = np.linspace(-np.pi / 2, np.pi / 2, 37, endpoint=False)
    result = compute_contacts(box_on_table(SIZE), _at_center(phis, (0.005, -0.004)), GripperSpec())
    points = result.points[result.metrics["contact_found"] == 1].reshape(-1, 3)
    on_x_face = np.isclose(np.abs(points[:, 0]), SIZE[0] / 2, atol=1e-6)
    on_y_face = np.isclose(np.abs(points[:, 1]), SIZE[1] / 2, atol=1e-6)
    assert np.all(on_x_face | on_y_face)
    assert np.allclose(points[:, 2], Z)


@pytest.mark.parametrize("friction", [0.3, 0.8])
def test_force_closure_exactly_within_the_friction_cone(friction):
    phis = np.linspace(-np.pi / 2, np.pi / 2, 721, endpoint=False)
    gripper = GripperSpec(friction=friction)
    m = compute_contacts(box_on_table(SIZE), _at_center(phis), gripper).metrics
    cone = np.arctan(friction)
    # Through the centre the closing line meets the x faces while |tan phi| < 3/2, at an
    # angle |phi| to their normal; otherwise the y faces, at pi/2 - |phi|.
    on_x_faces = np.abs(np.tan(phis)) < SIZE[1] / SIZE[0]
    angle_to_normal = np.where(on_x_faces, np.abs(phis), np.pi / 2 - np.abs(phis))
    expected = angle_to_normal <= cone
    # Skip the grasps that hit an edge exactly, where the face is ambiguous.
    clear = np.abs(np.abs(phis) - np.arctan(SIZE[1] / SIZE[0])) > 1e-3
    assert np.array_equal(m["force_closure"][clear] == 1, expected[clear])
    assert m["min_friction"][clear] == pytest.approx(np.tan(angle_to_normal[clear]), abs=1e-6)


def test_no_contact_for_grasps_that_miss_or_do_not_fit():
    gripper = GripperSpec()
    miss = compute_contacts(box_on_table(SIZE), _at_center([0.0, 0.3], (0.2, 0.0)), gripper)
    assert miss.metrics["contact_found"].tolist() == [0.0, 0.0]
    assert miss.metrics["force_closure"].tolist() == [0.0, 0.0]
    assert np.isnan(miss.metrics["grasp_width"]).all()
    wide = compute_contacts(box_on_table((0.12, 0.03, 0.05)), _at_center([0.0]), gripper)
    assert wide.metrics["contact_found"].tolist() == [0.0]
