"""The posteriori groups in PyBullet: nominal trial, shake, robust trials, and concavity."""

import numpy as np
import pytest
import trimesh

from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES, POSTERIORI_GROUPS
from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import load_mesh
from gmd.workers.metric_context import ObjectContext
from gmd.workers.metrics import MetricStore
from gmd.workers.physics import world_for
from gmd.workers.preparation import PrepareParams, prepare_object
from gmd.workers.sampling import Candidates

GRIPPER = GripperSpec()


def _prepare(tmp_path, cache, mesh, name, **params):
    path = tmp_path / f"{name}.stl"
    mesh.export(path)
    return prepare_object(load_mesh(path), GRIPPER, PrepareParams(**params), cache)


def _store(prepared, offsets, phis, z, object_id="object"):
    center = prepared.mesh.bounds.mean(axis=0)
    centers = np.array([[center[0] + dx, center[1] + dy, z] for dx, dy in offsets])
    context = ObjectContext(
        prepared.mesh,
        Candidates(centers, np.asarray(phis, float)),
        prepared.com,
        prepared.mass,
        prepared.collision_path,
        prepared.body_pose,
        GRIPPER,
        seed=3,
        object_id=object_id,
    )
    return MetricStore(context)


def _short_axis(prepared):
    return 0.0 if prepared.mesh.extents[0] < prepared.mesh.extents[1] else np.pi / 2


@pytest.fixture
def box(tmp_path, private_cache):
    return _prepare(
        tmp_path, private_cache, trimesh.creation.box((0.04, 0.06, 0.05)), "box", target_size=0.06
    )


def test_a_centred_grasp_on_a_box_succeeds_survives_the_shake_and_barely_slips(box):
    store = _store(box, [(0.0, 0.0)], [_short_axis(box)], z=0.02)
    store.compute("shake")
    store.compute("robust_trials")
    v = store.values
    assert v["sim_success"][0] == 1.0
    assert v["twist_success"][0] == 1.0 and v["approach_collision"][0] == 0.0
    assert v["max_shake_level"][0] == 4.0 and v["shake_rotation"][0] < 0.05
    assert v["lift_slip"][0] < 0.005 and v["shake_slip"][0] < 0.01
    assert v["robust_success_rate"][0] == 1.0
    # Shake ran the nominal trial on the way; the trial group is done without running again.
    assert store.done["trial"][0] and store.computed["trial"] == 0


def _steel_bar(tmp_path, cache, length):
    """A 3 x 3 cm bar of steel's density, ``length`` long, lying on the table."""
    box = trimesh.creation.box((length, 0.03, 0.03))
    return _prepare(tmp_path, cache, box, f"bar-{length}", target_size=length, density=8000.0)


def test_an_off_centre_grasp_on_a_long_heavy_bar_turns_or_drops_it(tmp_path, private_cache):
    bar = _steel_bar(tmp_path, private_cache, 0.24)
    across = _short_axis(bar)
    along = np.array([np.cos(across + np.pi / 2), np.sin(across + np.pi / 2)])
    # 1.7 kg: 10 cm off the centre gravity's 1.7 N m beats what the pads' friction resists
    # about the closing line (about 0.6 N m), at the centre it has no lever.
    store = _store(bar, [(0.0, 0.0), tuple(0.10 * along)], [across, across], z=0.015)
    store.compute_all(["trial", "pads"])
    v = store.values
    assert v["sim_success"][0] == 1.0 and v["lift_rotation"][0] < 0.05
    assert v["sim_success"][1] == 0.0 or v["lift_rotation"][1] > 0.2
    # The priori torsional margin foresees it: gravity beats the pads' friction only there.
    assert v["torsional_margin"][0] > 0.5 and v["torsional_margin"][1] < 0


def test_a_low_friction_grasp_slips_where_the_same_grasp_at_full_friction_holds(
    tmp_path, private_cache
):
    bar = _steel_bar(tmp_path, private_cache, 0.16)
    across = _short_axis(bar)
    # 2 x 0.1 x 40 N of friction against 1.15 kg: too little; at mu 0.8 six times enough.
    outcomes = {}
    for friction in (0.8, 0.1):
        gripper = GripperSpec(friction=friction)
        world = world_for(gripper)
        world.load_object(bar.collision_path, bar.mass, bar.body_pose)
        centre = bar.mesh.bounds.mean(axis=0)
        outcomes[friction] = world.run_trials(
            np.array([[centre[0], centre[1], 0.015]]), np.array([across])
        )
    assert bar.mass * 9.81 > 2 * 0.1 * GRIPPER.force_limit
    assert outcomes[0.8]["sim_success"][0] == 1.0 and outcomes[0.8]["lift_slip"][0] < 0.005
    assert outcomes[0.1]["sim_success"][0] == 0.0 and outcomes[0.1]["lift_slip"][0] > 0.03
    assert outcomes[0.1]["trial_invalid"][0] == 0.0  # a real failure, not a broken trial


def test_a_finger_landing_on_the_object_ends_the_trial_on_the_way_down(box):
    # Closing along the box's long side from its centre: the jaws open 10 cm, the box is
    # 4 x 6 cm, so the fingers clear it; 1.5 cm off along the axis, one lands on the top.
    axis = _short_axis(box) + np.pi / 2
    shift = (0.035 * np.cos(axis), 0.035 * np.sin(axis))
    store = _store(box, [(0.0, 0.0), shift], [axis, axis], z=0.02)
    store.compute_all(["trial", "collision"])
    v = store.values
    assert v["approach_collision"].tolist() == [0.0, 1.0]
    assert v["sim_success"][1] == 0.0 and np.isnan(v["final_width"][1])
    # The priori sweep sees the same collision before any trial.
    assert v["approach_clearance"][0] > 0 > v["approach_clearance"][1]


def test_a_ring_is_grasped_through_its_hole_not_as_its_convex_hull(tmp_path, private_cache):
    ring = trimesh.creation.annulus(r_min=0.035, r_max=0.045, height=0.03)
    prepared = _prepare(tmp_path, private_cache, ring, "ring", target_size=0.09)
    assert prepared.convex_parts > 1
    # Pinch the wall at +x: the left jaw descends into the hole (1 cm clear of the wall:
    # the decomposition's parts are a few millimetres fuller), the right one outside.
    store = _store(prepared, [(0.04, 0.0)], [0.0], z=0.02)
    store.compute("trial")
    assert store.values["sim_success"][0] == 1.0
    # A 1 cm wall; the decomposition's parts are a few millimetres fuller than the mesh.
    assert store.values["final_width"][0] < 0.02
    # The same grasp on the ring's convex hull (what PyBullet would collide without the
    # decomposition) cannot close on a 1 cm wall.
    hull_path = tmp_path / "hull.obj"
    hull = ring.convex_hull
    hull.apply_translation(-hull.center_mass)
    hull.export(hull_path)
    world = world_for(GRIPPER)
    world.load_object(str(hull_path), prepared.mass, prepared.body_pose)
    centre = prepared.mesh.bounds.mean(axis=0)
    hulled = world.run_trials(np.array([[centre[0] + 0.04, centre[1], 0.02]]), np.zeros(1))
    # On the hull the jaw meant for the hole lands on a solid top.
    assert hulled["approach_collision"][0] == 1.0


def test_the_same_seed_gives_the_same_posteriori_metrics(box):
    offsets = [(0.0, 0.0), (0.0, 0.012), (0.01, -0.01)]
    phis = [_short_axis(box), 0.3, -0.5]
    first = _store(box, offsets, phis, z=0.02)
    second = _store(box, offsets[::-1], phis[::-1], z=0.02)
    for store in (first, second):
        store.compute_all(POSTERIORI_GROUPS)
    for group in POSTERIORI_GROUPS:
        for name in GROUP_SPECS[group].names:
            np.testing.assert_array_equal(
                first.values[name], second.values[name][::-1], err_msg=name
            )


def test_every_metric_is_finite_or_null(box):
    store = _store(
        box, [(0.0, 0.0), (0.15, 0.0), (0.0, 0.02), (0.03, 0.035)], [0.0, 0.0, 0.7, -1.2], z=0.02
    )
    store.compute_all(GROUP_SPECS)
    for name in METRIC_NAMES:
        values = store.values[name]
        assert not np.any(np.isinf(values)), name
    # The grasp 15 cm away touches nothing: width and contact-based metrics are null.
    assert np.isnan(store.values["grasp_width"][1])
    assert store.values["sim_success"][1] == 0.0
    assert np.isnan(store.values["shake_slip"][1])


def test_stores_of_two_objects_can_take_turns_in_one_physics_world(box, tmp_path, private_cache):
    other = _prepare(
        tmp_path, private_cache, trimesh.creation.box((0.05, 0.05, 0.03)), "flat", target_size=0.05
    )
    phis = [_short_axis(box), 0.4]
    alone = _store(box, [(0.0, 0.0), (0.0, 0.01)], phis, z=0.02)
    alone.compute("trial")
    first = _store(box, [(0.0, 0.0), (0.0, 0.01)], phis, z=0.02)
    second = _store(other, [(0.0, 0.0)], [0.0], z=0.015, object_id="flat")
    first.compute("trial", [0])
    second.compute("trial")
    first.compute("trial", [1])
    for name in GROUP_SPECS["trial"].names:
        np.testing.assert_array_equal(first.values[name], alone.values[name], err_msg=name)


def test_a_jaw_enters_the_mug_where_its_convex_hull_is_solid(tmp_path, private_cache):
    from gmd.workers.contacts import compute_contacts
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.priori import collision_metrics
    from gmd.workers.sampling import sample_candidates

    entry = next(e for e in demo_corpus() if e.object_id == "objects/mug.urdf")
    mug = prepare_object(load_mesh(entry.path), GRIPPER, cache_dir=private_cache)
    hull = mug.mesh.convex_hull
    grasps = sample_candidates(mug.mesh.bounds, GRIPPER)
    contacts = compute_contacts(mug.mesh, grasps, GRIPPER).metrics
    closure = contacts["force_closure"] == 1
    clear = collision_metrics(mug.mesh, grasps, GRIPPER)["approach_clearance"]
    blocked = collision_metrics(hull, grasps, GRIPPER)["approach_clearance"]
    # Jaws that descend freely into the mug (inside the cup or the handle's opening) where
    # its hull is solid.
    inside = np.flatnonzero(closure & (clear > 0.003) & (blocked < -0.005))
    assert len(inside) > 0
    # The narrowest of them: jaws that would pinch a wall or the handle.
    chosen = inside[np.argsort(contacts["grasp_width"][inside])[:20]]
    world = world_for(GRIPPER)
    world.load_object(mug.collision_path, mug.mass, mug.body_pose)
    concave = world.run_trials(grasps.centers[chosen], grasps.phis[chosen])
    hull_path = tmp_path / "mug-hull.obj"
    hull.apply_transform(np.linalg.inv(mug.body_pose)).export(hull_path)
    world.load_object(str(hull_path), mug.mass, mug.body_pose)
    convex = world.run_trials(grasps.centers[chosen], grasps.phis[chosen])
    # Through the decomposition some jaws close on a wall or the handle (a gap of a
    # centimetre or two); on the hull every one of them lands on the solid top.
    pinched = concave["final_width"] < 0.025
    assert pinched.any()
    assert np.all(convex["approach_collision"][pinched] == 1.0)


def test_noisy_trials_stop_once_they_cannot_change_the_verdict_and_agree_with_all_five(box):
    # Grasps from the box's centre to beyond its edge: some hold under every draw, some
    # under none, some under a few.
    offsets = [(dx, 0.0) for dx in np.linspace(0.0, 0.03, 8)]
    phis = [_short_axis(box) + np.pi / 2] * 8
    rate = METRIC_NAMES.index("robust_success_rate")

    def accept(X):  # a rule on the noisy trials alone, so settling is exact
        return np.nan_to_num(X[:, rate], nan=0.0) >= 0.8

    sequential, full = _store(box, offsets, phis, z=0.02), _store(box, offsets, phis, z=0.02)
    everything = np.arange(len(offsets))
    settled = sequential.complete_until_settled(everything, accept)
    sequential_trials = sequential.context.trials.trials
    complete = full.complete(everything)
    assert np.array_equal(accept(settled), accept(complete))
    runs = sequential.aux["noisy_trials_aux"]
    assert (runs >= 1).all() and (runs <= 5).all() and runs.sum() < 5 * len(offsets)
    assert sequential_trials == runs.sum() + len(offsets)  # the noisy ones and each shake
    assert full.context.trials.trials == 6 * len(offsets)
    # A grasp that ran every draw has the full protocol's values.
    five = runs == 5
    np.testing.assert_array_equal(settled[five, rate], complete[five, rate])

    never = _store(box, offsets, phis, z=0.02)
    never.complete_until_settled(everything, lambda X: np.zeros(len(X), bool))
    assert never.context.trials.trials == len(offsets)  # no noisy trial can change "no"
    assert np.isnan(never.values["robust_success_rate"]).all()
    assert (never.aux["noisy_trials_aux"] == 0).all()
