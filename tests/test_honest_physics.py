"""Trials a real top-down gripper could make, on every demo object: the hand starts above
the object and never inside it, the grasp plane follows the fingers' reach, and every trial
output is one a rigid grasp can produce (or the trial is marked invalid)."""

import numpy as np
import pytest

from gmd.schema.metrics import METRIC_NAMES, METRIC_TO_GROUP
from gmd.workers.corpus import demo_corpus
from gmd.workers.gripper import PRESETS, GripperSpec
from gmd.workers.objects import object_metrics
from gmd.workers.params import JobParams
from gmd.workers.physics import world_for
from gmd.workers.sampling import SamplingParams, grasp_height
from gmd.workers.trials import TrialParams

pytestmark = pytest.mark.physics

PARAMS = JobParams.of(grid_step=0.01, angles=6)
TRIALS_PER_OBJECT = 24


@pytest.fixture(scope="module")
def demo_objects(tmp_path_factory):
    """Every demo object prepared as a job prepares it, with a seeded sample of its grasps
    (half of them in force closure, where trials get furthest)."""
    cache = tmp_path_factory.mktemp("honest-cache")
    objects = []
    for entry in demo_corpus():
        found = object_metrics(entry, PARAMS, cache)
        closure = np.flatnonzero(found.store.aux["force_closure"] == 1)
        other = np.setdiff1d(np.arange(len(found.store)), closure)
        rng = np.random.default_rng(7)
        half = TRIALS_PER_OBJECT // 2
        chosen = np.concatenate(
            [
                rng.choice(closure, min(half, len(closure)), replace=False),
                rng.choice(other, min(half, len(other)), replace=False),
            ]
        )
        objects.append((entry.object_id, found, np.sort(chosen).astype(np.int64)))
    return objects


def test_the_grasp_plane_is_within_the_fingers_reach_of_the_top():
    gripper, params = GripperSpec(), SamplingParams()
    reach = gripper.reach - params.reach_margin
    assert grasp_height(0.30, params, gripper) == pytest.approx(0.30 - reach)
    assert grasp_height(0.03, params, gripper) == pytest.approx(params.plane_clearance)
    # A short-fingered hand grasps a tall object nearer its top.
    short = GripperSpec(finger_length=0.03)
    assert grasp_height(0.30, params, short) == pytest.approx(0.30 - (0.02 - 0.01))
    # The palm's underside stays above the top by the margin at least.
    for top in (0.05, 0.12, 0.3):
        plane = grasp_height(top, params, gripper)
        assert plane + gripper.reach >= top + params.reach_margin - 1e-12


def test_presets_carry_their_datasheet_numbers():
    franka, robotiq = PRESETS["franka"], PRESETS["robotiq_2f85"]
    assert (franka.max_opening, franka.force_limit) == (0.08, 70.0)
    assert (robotiq.max_opening, robotiq.force_limit, robotiq.finger_width) == (0.085, 235.0, 0.022)


def test_no_trial_begins_with_the_hand_in_an_object_or_the_table(demo_objects):
    trial = TrialParams()
    for object_id, found, chosen in demo_objects:
        world = world_for(PARAMS.gripper)
        prepared = found.prepared
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        # Every object is grasped within reach of its top: the palm stays out of it.
        plane = found.candidates.centers[0, 2]
        assert plane + PARAMS.gripper.reach > prepared.mesh.bounds[1, 2], object_id
        for index in chosen:
            center, phi = found.candidates.centers[index], found.candidates.phis[index]
            start = world.approach_start(center, trial)
            assert start > world.object_top + PARAMS.gripper.tip_depth, object_id
            assert not world.hand_touches(center, phi, start), (object_id, index)


def test_every_trial_output_is_one_a_rigid_grasp_can_produce(demo_objects):
    gripper, trial = PARAMS.gripper, TrialParams()
    trials = invalid = collisions = agree = 0
    for object_id, found, chosen in demo_objects:
        store = found.store
        counted = store.context.trials
        trials_before, invalid_before = counted.trials, counted.n_invalid
        store.compute_all(["shake", "collision"], chosen)
        trials += counted.trials - trials_before
        invalid += counted.n_invalid - invalid_before
        # Every invalid trial is one of the chosen grasps', marked as such.
        assert counted.n_invalid - invalid_before == sum(store.aux["trial_invalid"][chosen] > 0)
        v = {name: store.values[name][chosen] for name in METRIC_NAMES}
        valid = store.aux["trial_invalid"][chosen] == 0
        ran = valid & (v["approach_collision"] == 0)
        width = v["final_width"][ran]
        assert np.all((width >= -0.003) & (width <= gripper.max_opening + 0.003)), object_id
        assert np.all(v["lift_ratio"][ran] <= trial.max_lift_ratio), object_id
        assert np.all(v["lift_slip"][ran] <= trial.lift_height + 0.3), object_id
        assert np.all(v["sim_success"][~valid] == 0), object_id
        # A trial that touched the object on the way down reports nothing else.
        hit = v["approach_collision"] == 1
        assert np.all(np.isnan(v["final_width"][hit])) and np.all(v["sim_success"][hit] == 0)
        collisions += int(hit.sum())
        agree += int(np.sum(hit == (v["approach_clearance"] < 0)))
    assert trials == TRIALS_PER_OBJECT * len(demo_objects)
    # The goal is under 0.1 %; the test allows 1 % so one odd object does not fail CI.
    assert invalid <= 0.01 * trials
    # The priori sweep and the simulated descent agree on which grasps collide.
    assert collisions > 0 and agree >= 0.9 * trials


def test_the_metric_registry_has_no_group_of_the_removed_copies():
    removed = {
        "width_margin",
        "force_closure",
        "min_friction",
        "gravity_torque_ratio",
        "table_contact_force",
        "shake_success",
    }
    assert not removed & set(METRIC_NAMES)
    added = {"normal_opposition", "torsional_margin", "palm_clearance", "robust_epsilon"}
    assert added | {"approach_collision", "shake_rotation"} <= set(METRIC_TO_GROUP)
