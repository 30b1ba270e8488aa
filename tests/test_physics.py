import hashlib

import numpy as np
import pytest

from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import load_mesh
from gmd.workers.physics import world_for
from gmd.workers.preparation import PrepareParams, object_density, prepare_object
from gmd.workers.trials import TRIAL_METRICS

SIZE = (0.04, 0.06, 0.05)


@pytest.fixture
def box_world(write_box, private_cache):
    gripper = GripperSpec()
    # target_size equal to the box's longest side keeps it at its true size.
    loaded = load_mesh(write_box(extents=SIZE))
    prepared = prepare_object(loaded, gripper, PrepareParams(target_size=0.06), private_cache)
    world = world_for(gripper)
    world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
    return world, prepared


def _grasps(prepared, offsets, phis, z=0.02):
    center = prepared.mesh.bounds.mean(axis=0)
    centers = np.array([[center[0] + dx, center[1] + dy, z] for dx, dy in offsets])
    return centers, np.asarray(phis, float)


def test_box_rests_upright_at_its_size(box_world, write_box):
    _, prepared = box_world
    assert prepared.mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-4)
    assert sorted(prepared.mesh.extents) == pytest.approx(sorted(SIZE), abs=1e-3)
    # Volume 1.2e-4 m^3 at the density its content hash draws from the documented range.
    density = object_density(load_mesh(write_box(extents=SIZE)).content_hash, PrepareParams())
    assert 200.0 <= density <= 1400.0
    assert prepared.mass == pytest.approx(1.2e-4 * density, rel=1e-3)


def test_densities_spread_over_the_documented_range_and_a_fixed_one_wins():
    params = PrepareParams()
    hashes = [hashlib.sha256(str(k).encode()).hexdigest() for k in range(64)]
    draws = [object_density(content_hash, params) for content_hash in hashes]
    assert min(draws) < 300 and max(draws) > 1000
    assert all(200.0 <= d <= 1400.0 for d in draws)
    assert object_density("ab" * 32, PrepareParams(density=500.0)) == 500.0


def test_trial_lifts_a_box_grasped_across_its_middle_and_not_air(box_world):
    world, prepared = box_world
    short_axis = 0.0 if prepared.mesh.extents[0] < prepared.mesh.extents[1] else np.pi / 2
    centers, phis = _grasps(prepared, [(0, 0), (0.15, 0.0)], [short_axis, short_axis])
    results = world.run_trials(centers, phis)
    assert set(results) == {
        *TRIAL_METRICS,
        "center_shift_aux",
        "neighbour_disturbed_aux",
        "trial_invalid",
    }
    assert results["trial_invalid"].tolist() == [0.0, 0.0]
    assert results["neighbour_disturbed_aux"].tolist() == [0.0, 0.0]  # no neighbours
    assert results["sim_success"].tolist() == [1.0, 0.0]
    assert results["lift_ratio"][0] > 0.9
    # PyBullet keeps a collision margin of about a millimetre on each side.
    assert results["final_width"][0] == pytest.approx(min(prepared.mesh.extents[:2]), abs=0.003)
    assert results["contact_points"][0] >= 2
    assert results["contact_points"][1] == 0
    assert results["lift_slip"][0] < 0.01


def test_trials_are_deterministic_and_independent_of_order(box_world):
    world, prepared = box_world
    centers, phis = _grasps(prepared, [(0, 0), (0.01, 0.005), (-0.012, 0.0)], [0.0, 0.3, -0.6])
    forward = world.run_trials(centers, phis)
    backward = world.run_trials(centers[::-1], phis[::-1])
    for name in TRIAL_METRICS:
        np.testing.assert_array_equal(forward[name], backward[name][::-1], err_msg=name)


def test_an_objects_labels_do_not_depend_on_what_the_worker_did_before(private_cache):
    # A retried shard runs in another worker, whose world has simulated other objects.
    # Found by the chaos test: PyBullet's body ids and cached contacts used to change
    # outcomes (demo object 004 gave 19 positives alone, 16 after objects 000 and 001).
    # Every object now starts from a world built afresh.
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.params import JobParams
    from gmd.workers.pipeline import process_object

    params = JobParams.of(
        grid_step=0.012, angles=8, views=1, image_size=64, evaluator="provisional"
    )
    demo = demo_corpus()
    alone = process_object(demo[4], params, private_cache)
    for other in (demo[0], demo[1]):
        process_object(other, params, private_cache)
    later = process_object(demo[4], params, private_cache)
    assert alone.record.n_positive > 0
    for name in ("label", "sim_success", "final_width", "lift_slip"):
        np.testing.assert_array_equal(alone.grasps[name], later.grasps[name], err_msg=name)
