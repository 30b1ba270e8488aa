"""Analytic checks of the priori groups on generated primitives."""

import numpy as np
import pytest
import trimesh

from gmd.workers.contacts import compute_contacts
from gmd.workers.gripper import GripperSpec
from gmd.workers.priori import (
    collision_metrics,
    footprint_minor_angle,
    mass_metrics,
    object_radius,
    pad_metrics,
    perturbed_candidates,
    robust_offsets,
    shape_metrics,
)
from gmd.workers.sampling import Candidates
from gmd.workers.wrench import epsilon_by_hull, primitive_wrenches, wrench_metrics

from .helpers import box_on_table

GRIPPER = GripperSpec()
RADIUS = 0.03
HEIGHT = 0.06


def _cylinder():
    mesh = trimesh.creation.cylinder(radius=RADIUS, height=HEIGHT, sections=720)
    return mesh.apply_translation([0, 0, HEIGHT / 2])


def _grasps(centers, phis):
    return Candidates(np.asarray(centers, float), np.asarray(phis, float))


def test_cylinder_chords_match_their_closed_form():
    # A chord at offset d from the axis: width 2 sqrt(r^2 - d^2), normals at asin(d/r).
    offsets = np.array([0.0, 0.005, 0.012, 0.02, 0.026])
    grasps = _grasps([[0.0, d, 0.03] for d in offsets], np.zeros(len(offsets)))
    m = compute_contacts(_cylinder(), grasps, GRIPPER).metrics
    angle = np.arcsin(offsets / RADIUS)
    facet = np.pi / 720  # the largest normal error of a 720-sided cylinder
    assert m["contact_found"].tolist() == [1.0] * 5
    assert m["grasp_width"] == pytest.approx(2 * np.sqrt(RADIUS**2 - offsets**2), abs=2e-5)
    np.testing.assert_allclose(m["antipodal_angle"], angle, atol=facet)
    # A cylinder's normals point through its axis: they oppose at twice the chord's angle.
    np.testing.assert_allclose(m["normal_opposition"], 2 * angle, atol=2 * facet)
    closure = angle <= np.arctan(GRIPPER.friction)
    assert m["force_closure"].tolist() == closure.astype(float).tolist()
    assert closure.tolist() == [True, True, True, False, False]


def test_sphere_through_its_centre_is_a_diameter():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.025)
    grasps = _grasps([[0.0, 0.0, 0.0]] * 3, [0.0, 0.7, -1.2])
    m = compute_contacts(sphere, grasps, GRIPPER).metrics
    assert m["grasp_width"] == pytest.approx([0.05] * 3, rel=2e-3)
    assert np.all(m["force_closure"] == 1)


def test_a_box_too_wide_for_the_gripper_has_no_contact_and_the_jaws_land_on_it():
    wide = box_on_table((0.14, 0.04, 0.05))
    grasps = _grasps([[0.0, 0.0, 0.02]] * 2, [0.0, np.pi / 2])
    m = compute_contacts(wide, grasps, GRIPPER).metrics
    assert m["contact_found"].tolist() == [0.0, 1.0]
    assert m["force_closure"].tolist() == [0.0, 1.0]
    clearance = collision_metrics(wide, grasps, GRIPPER)["approach_clearance"]
    # Across the long side the open jaws come down on the top face, 0.05 - (0.02 - 0.01).
    assert clearance[0] == pytest.approx(-0.04, abs=1e-6)
    # Across the short side they clear it: the tips stop 1 cm above the table.
    assert clearance[1] == pytest.approx(0.01, abs=1e-6)


def test_the_palm_is_swept_too_and_a_grasp_too_deep_in_a_tall_box_hits_it():
    tall = box_on_table((0.04, 0.04, 0.15))
    # Planes 2 cm and 13 cm up: the palm's underside sits reach = 5 cm above each.
    grasps = _grasps([[0.0, 0.0, 0.02], [0.0, 0.0, 0.13]], [0.0, 0.0])
    m = collision_metrics(tall, grasps, GRIPPER)
    assert m["palm_clearance"] == pytest.approx([0.07 - 0.15, 0.18 - 0.15], abs=1e-6)
    # The fingers clear the 4 cm box either way; the palm decides the deep one.
    assert m["approach_clearance"][0] == pytest.approx(-0.08, abs=1e-6)
    assert m["approach_clearance"][1] > 0


def test_collision_sees_a_neighbouring_part_under_an_open_jaw():
    box = box_on_table((0.04, 0.04, 0.05))
    post = box_on_table((0.01, 0.01, 0.03)).apply_translation([0.055, 0.0, 0.0])
    both = trimesh.util.concatenate([box, post])
    clearance = collision_metrics(both, _grasps([[0.0, 0.0, 0.02]], [0.0]), GRIPPER)
    assert clearance["approach_clearance"][0] == pytest.approx(0.01 - 0.03, abs=1e-6)


def _box_wrench(mu, phis, offsets):
    box = box_on_table((0.04, 0.06, 0.05))
    centers = [[dx, dy, 0.025] for dx, dy in offsets]
    grasps = _grasps(centers, phis)
    gripper = GripperSpec(friction=mu)
    contacts = compute_contacts(box, grasps, gripper)
    com = np.array([0.0, 0.0, 0.025])
    closure = contacts.metrics["force_closure"] == 1
    metrics = wrench_metrics(
        contacts.points, -contacts.normals, closure, com, object_radius(box, com), mu
    )
    return closure, metrics


def test_epsilon_is_zero_exactly_where_force_closure_fails_and_grows_with_friction():
    phis = np.linspace(-0.9, 0.9, 13)
    offsets = [(0.0, 0.0)] * 13
    closure, low = _box_wrench(0.4, phis, offsets)
    assert 0 < closure.sum() < len(closure)
    assert np.all((low["epsilon_quality"] > 0) == closure)
    assert np.all((low["wrench_volume"] > 0) == closure)
    closure_high, high = _box_wrench(0.8, phis, offsets)
    assert np.all(closure_high[closure])
    assert np.all(high["epsilon_quality"][closure] > low["epsilon_quality"][closure])
    assert np.all(high["wrench_volume"][closure] > low["wrench_volume"][closure])


def test_batched_epsilon_equals_one_qhull_call_per_grasp():
    rng = np.random.default_rng(7)
    n = 300
    phis = rng.uniform(-np.pi / 2, np.pi / 2, n)
    axes = np.stack([np.cos(phis), np.sin(phis), np.zeros(n)], axis=1)
    centers = rng.normal(0.0, 0.01, (n, 3))
    half = rng.uniform(0.01, 0.04, (n, 1))
    points = np.stack([centers - half * axes, centers + half * axes], axis=1)

    def tilted(v):
        v = v + rng.normal(0.0, 0.4, v.shape)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    inward = np.stack([tilted(axes), tilted(-axes)], axis=1)
    worst = np.maximum(
        np.arccos(np.clip(np.einsum("ij,ij->i", inward[:, 0], axes), -1, 1)),
        np.arccos(np.clip(np.einsum("ij,ij->i", inward[:, 1], -axes), -1, 1)),
    )
    closure = worst <= np.arctan(0.8)
    assert 0.2 < closure.mean() < 0.8
    com = np.array([0.002, -0.001, 0.0])
    batched = wrench_metrics(points, inward, closure, com, 0.06, 0.8)
    _, wrenches = primitive_wrenches(points, inward, com, 0.06, 0.8)
    reference = np.array([epsilon_by_hull(w) for w in wrenches])
    np.testing.assert_allclose(
        batched["epsilon_quality"][closure], reference[closure, 0], rtol=1e-9
    )
    np.testing.assert_allclose(batched["wrench_volume"][closure], reference[closure, 1], rtol=1e-9)
    assert np.all(batched["epsilon_quality"][~closure] == 0)


def test_symmetric_contacts_fall_back_to_qhull_for_the_volume():
    # Exactly opposite normals make facets with more vertices than the join formula expects.
    points = np.array([[[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0]]])
    inward = np.array([[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]])
    batched = wrench_metrics(points, inward, np.array([True]), np.zeros(3), 0.05, 0.8)
    _, wrenches = primitive_wrenches(points, inward, np.zeros(3), 0.05, 0.8)
    epsilon, volume = epsilon_by_hull(wrenches[0])
    assert batched["epsilon_quality"][0] == pytest.approx(epsilon, rel=1e-9)
    assert batched["wrench_volume"][0] == pytest.approx(volume, rel=1e-9)


def test_mass_metrics_vanish_through_the_centre_of_a_symmetric_box():
    box = box_on_table((0.04, 0.06, 0.05))
    com = np.array([0.0, 0.0, 0.025])
    grasps = _grasps([[0.0, 0.0, 0.025], [0.0, 0.01, 0.025]], [0.0, 0.0])
    contacts = compute_contacts(box, grasps, GRIPPER)
    m = mass_metrics(grasps, contacts.points, com, object_radius(box, com))
    assert m["com_offset"] == pytest.approx([0.0, 0.01], abs=1e-9)
    assert m["center_distance"][0] == pytest.approx(0.0, abs=1e-9)


def test_the_torsional_margin_weighs_gravity_against_the_pads_friction():
    box = box_on_table((0.04, 0.06, 0.05))
    com = np.array([0.0, 0.0, 0.025])
    grasps = _grasps([[0.0, 0.0, 0.03], [0.0, 0.01, 0.03]], [0.0, 0.0])
    m = pad_metrics(box, grasps, GRIPPER, com, 0.06)
    assert m["torsional_margin"][0] == pytest.approx(1.0)
    # 1 cm across the axis: 0.06 kg * 9.81 * 0.01 m against 2 pads * 0.8 * 40 N times the
    # mean lever of the touching rays (3 rows of 5 across the 2 cm pad, 1-2 cm up).
    assert 0.9 < m["torsional_margin"][1] < 1.0
    heavy = pad_metrics(box, grasps, GRIPPER, com, 30.0)["torsional_margin"]
    assert heavy[0] == pytest.approx(1.0) and heavy[1] < 0


def test_axis_alignment_tells_the_short_side_from_the_long_side():
    box = box_on_table((0.04, 0.08, 0.05))
    minor = footprint_minor_angle(box)
    aligned = shape_metrics(_grasps([[0, 0, 0.02]] * 2, [0.0, np.pi / 2]), minor)
    assert aligned["axis_alignment"] == pytest.approx([1.0, 0.0], abs=1e-9)


def test_pads_on_a_flat_face_are_flat_and_a_corner_touches_less():
    box = box_on_table((0.04, 0.06, 0.05))
    grasps = _grasps([[0.0, 0.0, 0.03], [0.0, 0.027, 0.03]], [0.0, 0.0])
    m = pad_metrics(box, grasps, GRIPPER, np.array([0.0, 0.0, 0.025]), 0.06)
    assert m["pad_normal_spread"][0] == pytest.approx(0.0, abs=1e-9)
    # The pad reaches from the tip 1 cm below the grasp plane to 5 cm above it; the box top
    # is 2 cm above, so 3 of its 6 cm touch: 3 of 5 rows (rows sit at cell centres).
    assert m["pad_occupancy"][0] == pytest.approx(0.6)
    assert m["pad_occupancy"][1] < m["pad_occupancy"][0]


def test_robust_force_closure_drops_near_the_edge_of_the_friction_cone():
    offsets = robust_offsets(np.random.default_rng(0), 10, 0.0025, np.deg2rad(5))
    cylinder = _cylinder()
    # asin(d / r) = atan(0.8) at d = 0.0187: right on the cone's edge half the draws fail.
    grasps = _grasps([[0.0, 0.0, 0.03], [0.0, 0.0187, 0.03]], [0.0, 0.0])
    perturbed = compute_contacts(cylinder, perturbed_candidates(grasps, offsets), GRIPPER)
    robust = perturbed.metrics["force_closure"].reshape(2, len(offsets)).mean(axis=1)
    assert robust[0] == 1.0
    assert 0.0 < robust[1] < 1.0


def test_the_wrench_volume_of_nearly_degenerate_wrenches_is_measured_not_raised():
    """Wrenches on a hyperplane of the 6-d space make qhull fail (as its exact merging
    failed on two grasps of a 1,000-scene job, and failed their shards); the volume then
    comes from joggled input: about zero, never an exception that fails the object."""
    from scipy.spatial import ConvexHull, QhullError

    from gmd.workers.wrench import _hull_volume

    rng = np.random.default_rng(0)
    flat = np.hstack([rng.normal(size=(32, 5)), np.zeros((32, 1))])
    with pytest.raises(QhullError):
        ConvexHull(flat)
    solid = rng.normal(size=(32, 6))
    assert _hull_volume(solid) == pytest.approx(ConvexHull(solid).volume)
    assert 0.0 <= _hull_volume(flat) < 1e-6 * _hull_volume(solid)
