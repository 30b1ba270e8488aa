"""The independent judge against physics we can write down, and its independence."""

import subprocess
import sys
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from gmd.workers.gripper import GripperSpec
from gmd.workers.judge import JudgeObject, JudgeParams, convex_parts
from gmd.workers.judge_attempts import AttemptNoise, Judge, judge_grasps, judge_labels

# The static checks: no tugs or shakes, a slow lift (its peak acceleration 1.5 % of g), so
# that holding is friction against weight alone.
STATIC = JudgeParams(tug_fraction=0.0, shake_amplitude=0.0, lift_time=2.0)


def resting_box(size, mass: float) -> JudgeObject:
    box = trimesh.creation.box(size)
    box.apply_translation((0.0, 0.0, size[2] / 2))
    return JudgeObject.from_mesh(box, mass, box.center_mass)


@pytest.mark.parametrize("force, friction", [(10.0, 0.8), (5.0, 0.5)])
def test_a_pinched_box_holds_exactly_while_friction_carries_its_weight(force, friction):
    gripper = GripperSpec(force_limit=force, friction=friction)
    expected = 2 * friction * force / 9.81  # kg: two pads, each mu * F, against m g

    def holds(mass: float) -> bool:
        judge = Judge(resting_box((0.04, 0.04, 0.06), mass), gripper, STATIC)
        return judge.attempt((0.0, 0.0, 0.03, 0.0)) == "held"

    assert holds(0.5 * expected) and not holds(1.5 * expected)
    low, high = 0.5 * expected, 1.5 * expected
    for _ in range(6):  # bisection to 1.6 % of the threshold
        middle = (low + high) / 2
        low, high = (middle, high) if holds(middle) else (low, middle)
    assert (low + high) / 2 == pytest.approx(expected, rel=0.10)


def test_a_grasp_beside_the_object_fails():
    judge = Judge(resting_box((0.04, 0.04, 0.06), 0.2), GripperSpec())
    rate, outcomes = judge.success_rate((0.15, 0.0, 0.03, 0.0), np.random.default_rng(0), 10)
    assert rate == 0.0
    assert outcomes == Counter(closing=10)  # the fingers met each other, not the box
    # The same box, grasped across its middle, holds.
    rate, _ = judge.success_rate((0.0, 0.0, 0.03, 0.0), np.random.default_rng(0), 10)
    assert rate >= 0.9


def test_fingers_that_land_on_the_object_fail():
    # 14 cm along the closing axis: wider than the 10 cm opening, so the fingers come down
    # on its top; across it (phi = pi/2) the 4 cm side fits.
    judge = Judge(resting_box((0.14, 0.04, 0.05), 0.3), GripperSpec())
    rate, outcomes = judge.success_rate((0.0, 0.0, 0.025, 0.0), np.random.default_rng(1), 10)
    assert rate == 0.0 and outcomes == Counter(approach=10)
    rate, _ = judge.success_rate((0.0, 0.0, 0.025, np.pi / 2), np.random.default_rng(1), 10)
    assert rate >= 0.9


def test_a_heavy_bar_held_far_from_its_centre_of_mass_rotates_out():
    # 30 cm, 1.5 kg: 12 cm off the centre, gravity's torque (1.8 N m) beats what the pads'
    # friction can resist; at the centre there is no torque to resist.
    bar = resting_box((0.03, 0.30, 0.03), 1.5)
    judge = Judge(bar, GripperSpec())
    central, _ = judge.success_rate((0.0, 0.0, 0.015, 0.0), np.random.default_rng(2), 20)
    far, outcomes = judge.success_rate((0.0, 0.12, 0.015, 0.0), np.random.default_rng(2), 20)
    assert central >= 0.8
    assert far <= 0.1
    assert outcomes["lift"] >= 15  # it turned in the hand as it was lifted


def test_the_noise_moves_every_attempt_and_the_same_seed_repeats_the_rates():
    obj = resting_box((0.05, 0.05, 0.08), 0.2)
    grasps = np.array([[0.0, 0.0, 0.04, 0.0], [0.02, 0.0, 0.04, 0.3], [0.04, 0.0, 0.04, 0.0]])
    params = JudgeParams(attempts=8)
    first, outcomes = judge_grasps(obj, grasps, GripperSpec(), params, np.random.default_rng(5))
    again, _ = judge_grasps(obj, grasps, GripperSpec(), params, np.random.default_rng(5))
    assert np.array_equal(first, again)
    assert sum(outcomes.values()) == 3 * 8
    draws = [AttemptNoise.draw(params, np.random.default_rng(s)) for s in range(50)]
    dx = np.array([d.dx for d in draws])
    assert 0.5 * params.position_noise < dx.std() < 1.5 * params.position_noise
    factors = np.array([d.friction_factor for d in draws])
    assert np.all(np.abs(factors - 1) <= params.friction_spread) and factors.std() > 0.05
    # An attempt's noise is undone before the next: the nominal model is back after it.
    judge = Judge(obj, GripperSpec(), params)
    nominal = judge.model.body_mass[judge._object]
    judge.attempt(grasps[0], replace(AttemptNoise(), mass_factor=1.3))
    judge.attempt(grasps[0])
    assert judge.model.body_mass[judge._object] == pytest.approx(nominal)


def test_the_label_is_the_success_rate_against_the_threshold_fixed_in_advance():
    params = JudgeParams()
    assert params.success_threshold == 0.8 and params.attempts >= 20
    rates = np.array([0.0, 0.75, 0.8, 1.0])
    assert judge_labels(rates, params).tolist() == [0, 0, 1, 1]


def test_a_concave_object_is_decomposed_into_its_own_parts_and_cached(tmp_path):
    # A U: two posts on a base, a 7 cm gap between them that the hull would fill.
    base = trimesh.creation.box((0.11, 0.03, 0.02))
    posts = [trimesh.creation.box((0.02, 0.03, 0.06)) for _ in range(2)]
    posts[0].apply_translation((-0.045, 0.0, 0.04))
    posts[1].apply_translation((0.045, 0.0, 0.04))
    u_shape = trimesh.boolean.union([base, *posts], engine="manifold")
    u_shape.apply_translation((0.0, 0.0, 0.01))
    obj = JudgeObject.from_mesh(u_shape, 0.2, u_shape.center_mass)
    parts = convex_parts(obj, JudgeParams(), tmp_path)
    assert 2 <= len(parts) <= JudgeParams().max_convex_parts
    volume = sum(trimesh.convex.convex_hull(p).volume for p in parts)
    assert volume < 0.8 * u_shape.convex_hull.volume  # the gap stays open
    assert volume == pytest.approx(u_shape.volume, rel=0.25)
    assert len(list((tmp_path / "judge").glob("*.npz"))) == 1
    again = convex_parts(obj, JudgeParams(), tmp_path)
    assert all(np.array_equal(a, b) for a, b in zip(parts, again, strict=True))
    # Pinching the left post puts the right finger down into the gap, above the base: it
    # meets nothing there, where the hull would have stopped it on the way down.
    judge = Judge(obj, GripperSpec(), cache_dir=tmp_path)
    assert judge.attempt((-0.045, 0.0, 0.05, 0.0)) != "approach"
    # A convex box is its own hull, and needs no decomposition.
    assert len(convex_parts(resting_box((0.04, 0.04, 0.04), 0.1), JudgeParams())) == 1


def _beside(dx: float) -> np.ndarray:
    transform = np.eye(4)
    transform[0, 3] = dx
    return transform


def test_in_a_scene_a_neighbour_in_the_way_or_dragged_along_fails_the_attempt():
    """A 3 cm box and a copy beside it along the closing axis, each 0.1 kg: centred under
    the path of the open finger, the neighbour fails the approach; touching the box, both
    inside the opening, one finger closes on the neighbour, not the box; 30 cm away the
    same grasp holds the box alone. A small box lying on its top rides up with it: the
    lift drags a neighbour along, a failure."""
    gripper = GripperSpec()
    box = resting_box((0.03, 0.04, 0.05), 0.1)
    grasp = (0.0, 0.0, 0.025, 0.0)  # closing along x, across the 3 cm side
    under_finger = gripper.max_opening / 2 + gripper.finger_thickness / 2

    def outcomes(dx: float, at=grasp) -> Counter:
        judge = Judge(box, gripper, STATIC, neighbours=[(box, _beside(dx))])
        return judge.success_rate(at, np.random.default_rng(2), 6)[1]

    assert outcomes(0.30) == Counter(held=6)
    assert outcomes(under_finger) == Counter(approach=6)
    assert outcomes(0.03, at=(0.015, 0.0, 0.025, 0.0)) == Counter(closing=6)
    rider, on_top = resting_box((0.02, 0.02, 0.01), 0.02), np.eye(4)
    on_top[2, 3] = 0.05
    judge = Judge(box, gripper, STATIC, neighbours=[(rider, on_top)])
    assert judge.success_rate(grasp, np.random.default_rng(2), 6)[1] == Counter(neighbour=6)


def test_the_judge_says_how_far_its_world_moved_the_object_before_any_attempt():
    box = resting_box((0.03, 0.04, 0.05), 0.1)
    assert Judge(box, GripperSpec()).settle_shift < 0.001  # resting: it stays
    # Given 2 cm above the table (where it lies in the target's transform), it falls.
    raised = _beside(0.0)
    raised[2, 3] = 0.02
    fallen = Judge(box, GripperSpec(), transform=raised).settle_shift
    assert 0.015 < fallen < 0.025


def test_the_judge_loads_nothing_of_the_metrics_or_pybullet():
    code = (
        "import sys, gmd.workers.judge, gmd.workers.judge_attempts; import mujoco;"
        "bad = [m for m in sys.modules if m.startswith(('pybullet', 'gmd.workers.metric',"
        " 'gmd.schema.metrics', 'gmd.workers.physics', 'gmd.workers.trials',"
        " 'gmd.workers.shake', 'gmd.evaluator'))]; print(bad)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
