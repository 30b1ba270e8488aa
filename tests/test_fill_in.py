"""Where the fill-in budget goes (workers/fill_in.py) and the floor of kept negatives
(workers/balance.py)."""

import numpy as np
import pytest

from gmd.evaluator.decision import ChosenFillIn
from gmd.workers.balance import balance
from gmd.workers.fill_in import EvenFillIn, RankedFillIn
from gmd.workers.job import JobSpec
from gmd.workers.sampling import Candidates

STEP, ANGLES = 0.005, 20


def grid_candidates(side=10) -> Candidates:
    """A ``side`` x ``side`` grid of centres at ``STEP``, times ``ANGLES`` angles."""
    xs, ys = np.meshgrid(np.arange(side) * STEP, np.arange(side) * STEP)
    centers = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.02)])
    phis = -np.pi / 2 + np.arange(ANGLES) * np.pi / ANGLES
    return Candidates(np.repeat(centers, ANGLES, axis=0), np.tile(phis, len(centers)))


def ranked(candidates, budget=24, target=0, seed=0) -> RankedFillIn:
    rng = np.random.default_rng(seed)
    return RankedFillIn.for_job(candidates, budget, target, STEP, ANGLES, rng)


def run_rounds(fill_in, passed, prior, truth):
    """Every round of ``fill_in`` against the ground truth labels ``truth``; the rounds."""
    filled, rounds = np.zeros(0, np.int64), []
    while len(batch := fill_in.next_round(passed, prior, filled, truth[filled])):
        assert not np.isin(batch, filled).any() and np.isin(batch, passed).all()
        rounds.append(batch)
        filled = np.concatenate([filled, batch])
    return rounds


def test_the_ranked_fill_in_takes_the_best_scored_first_and_spends_the_budget_once():
    candidates = grid_candidates()
    passed = np.arange(0, len(candidates), 3)
    prior = np.random.default_rng(1).random(len(passed))
    truth = np.zeros(len(candidates), np.int8)  # nothing confirmed: no refinement
    rounds = run_rounds(ranked(candidates), passed, prior, truth)
    filled = np.concatenate(rounds)
    assert len(filled) == 24 and len(rounds) == 4
    assert np.array_equal(np.sort(filled), np.sort(passed[np.argsort(-prior)[:24]]))
    # The same object's seed gives the same rounds: a resumed job fills in the same grasps.
    again = run_rounds(ranked(candidates), passed, prior, truth)
    assert all(np.array_equal(a, b) for a, b in zip(rounds, again, strict=True))


def test_the_ranked_fill_in_refines_around_a_confirmed_positive():
    candidates = grid_candidates()
    passed = np.arange(len(candidates))
    # One good spot scored low, which the first round finds only because it is first in
    # the seeded order among equal scores: everything else scores 0.2, the spot 0.3.
    spot = 45 * ANGLES + 10  # centre (5, 4) of the grid, angle 10
    prior = np.full(len(passed), 0.2)
    prior[spot] = 0.3
    offset = candidates.centers[:, :2] - candidates.centers[spot, :2]
    turn = np.abs(candidates.phis - candidates.phis[spot])
    # The positives: the spot's neighbourhood, 4 grid steps around it, 2 angle steps.
    good = (np.hypot(*offset.T) <= 4 * STEP + 1e-9) & (turn <= 2 * np.pi / ANGLES + 1e-9)
    truth = good.astype(np.int8)
    rounds = run_rounds(ranked(candidates), passed, prior, truth)
    assert spot in rounds[0]
    # The round after the spot is confirmed is spent next to what round one confirmed
    # (2 grid steps, 2 angle steps).
    confirmed = rounds[0][truth[rounds[0]] == 1]
    for grasp in rounds[1]:
        offset = candidates.centers[confirmed, :2] - candidates.centers[grasp, :2]
        turn = np.abs(candidates.phis[confirmed] - candidates.phis[grasp])
        assert (
            (np.hypot(*offset.T) <= 2 * STEP + 1e-9) & (turn <= 2 * np.pi / ANGLES + 1e-9)
        ).any()
    # Spreading the same budget evenly finds far fewer of the positives.
    even = EvenFillIn(candidates, 24, 0.04, np.random.default_rng(0))
    spread = np.concatenate(run_rounds(even, passed, prior, truth))
    found = truth[np.concatenate(rounds)].sum()
    assert len(spread) == 24 and 2 * truth[spread].sum() <= found


def test_the_ranked_fill_in_stops_at_its_target():
    candidates = grid_candidates()
    passed = np.arange(len(candidates))
    truth = np.ones(len(candidates), np.int8)
    rounds = run_rounds(
        ranked(candidates, budget=40, target=12), passed, np.zeros(len(passed)), truth
    )
    assert sum(len(r) for r in rounds) == 20  # two rounds of ten: the second reaches 12


def test_a_chosen_fill_in_is_one_round():
    chosen = np.array([3, 5])
    fill_in = ChosenFillIn(chosen)
    assert np.array_equal(
        fill_in.next_round(np.arange(9), np.zeros(9), np.zeros(0, int), []), chosen
    )
    assert len(fill_in.next_round(np.arange(9), np.zeros(9), chosen, np.ones(2))) == 0


@pytest.mark.parametrize(
    "positives, fine, coarse, floor, kept_fine, kept_coarse",
    [
        (0, 5, 30, 16, 5, 11),  # no positive: the floor, the hard negatives first
        (0, 30, 30, 16, 16, 0),
        (0, 3, 4, 16, 3, 4),  # fewer negatives than the floor: all of them
        (20, 30, 30, 16, 10, 10),  # enough positives: as many negatives, half and half
        (6, 30, 30, 16, 13, 3),  # 3 and 3 balance the positives, 10 more fine reach 16
        (0, 5, 30, 0, 0, 0),  # no floor: nothing without a positive, as before
    ],
)
def test_the_kept_negatives_have_a_floor_of_hard_ones_first(
    positives, fine, coarse, floor, kept_fine, kept_coarse
):
    labels = np.array([1] * positives + [0] * (fine + coarse))
    rejected_by = np.array([""] * positives + ["fine"] * fine + ["coarse"] * coarse, object)
    keep = balance(labels, rejected_by, np.random.default_rng(0), floor)
    assert (labels[keep] == 1).sum() == positives
    assert (rejected_by[keep] == "fine").sum() == kept_fine
    assert (rejected_by[keep] == "coarse").sum() == kept_coarse


def test_the_fill_in_options_are_the_job_specs():
    # The defaults chosen by issue 31's 100-object run (BENCHMARKS.md).
    assert JobSpec().fill_in == "even" and JobSpec().negatives_floor == 16
    assert JobSpec().operating_point == "votes" and JobSpec().fill_in_budget == 24
    with pytest.raises(ValueError, match="fill_in"):
        JobSpec(fill_in="everywhere")


def test_a_job_stored_before_the_options_keeps_its_behaviour():
    from gmd.workers.params import JobParams

    stored = JobParams.of().to_dict()
    for option in ("fill_in", "negatives_floor"):
        del stored["spec"][option]
    legacy = JobParams.from_dict(stored)
    assert legacy.spec.fill_in == "even" and legacy.spec.negatives_floor == 0
    # A job stored with its options keeps them, whatever the defaults are now.
    stored = JobParams.of(fill_in="ranked", negatives_floor=4).to_dict()
    assert JobParams.from_dict(stored).spec.fill_in == "ranked"
    assert JobParams.from_dict(stored).spec.negatives_floor == 4


def test_the_training_point_keeps_every_votes_positive_and_more(private_cache):
    from gmd.evaluator.registry import cached_evaluator
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.params import JobParams
    from gmd.workers.pipeline import process_object

    entry = demo_corpus()[9]  # random_urdfs 009: positives on a coarse grid
    kept = {}
    for point in ("votes", "training"):
        params = JobParams.of(
            grid_step=0.02,
            angles=6,
            views=1,
            image_size=64,
            fill_in_budget=0,
            operating_point=point,
        )
        decider = cached_evaluator("default", None, params.gripper.friction)
        grasps = process_object(entry, params, private_cache, decider).grasps
        positive = grasps["label"] == 1
        kept[point] = set(grasps["candidate_id"][positive].tolist())
        # Every fully labelled grasp has its quality; the label follows the point.
        fine = grasps["stage"] == "fine"
        assert np.isfinite(grasps["quality"][fine]).all()
        assert np.isnan(grasps["quality"][~fine]).all()
    # The shipped evaluator's votes need a mean probability of at least 0.82, whose quality
    # is above the training point's threshold: the training point keeps a superset.
    assert kept["votes"] <= kept["training"] and len(kept["training"]) > len(kept["votes"])


def test_the_job_specs_operating_points_are_the_fine_models():
    from typing import get_args

    from gmd.evaluator.fine import OPERATING_POINTS
    from gmd.workers.job import OperatingPoint

    # Written twice so that the spec imports no model: this keeps the two lists one.
    assert get_args(OperatingPoint) == OPERATING_POINTS
