import numpy as np

from gmd.evaluator.labelling import balance, provisional_labels


def test_provisional_label_needs_closure_and_success():
    metrics = {
        "force_closure": np.array([1, 1, 0, 0], float),
        "sim_success": np.array([1, 0, np.nan, np.nan]),
    }
    labels, rejected_by = provisional_labels(metrics)
    assert labels.tolist() == [1, 0, 0, 0]
    assert rejected_by.tolist() == ["", "fine", "coarse", "coarse"]


def test_balance_keeps_all_positives_and_half_negatives_from_each_stage():
    labels = np.array([1] * 10 + [0] * 100)
    rejected_by = np.array([""] * 10 + ["coarse"] * 60 + ["fine"] * 40, dtype=object)
    keep = balance(labels, rejected_by, np.random.default_rng(0))
    assert set(np.flatnonzero(labels == 1)) <= set(keep)
    negatives = keep[labels[keep] == 0]
    assert len(negatives) == 10
    assert (rejected_by[negatives] == "coarse").sum() == 5
    assert (rejected_by[negatives] == "fine").sum() == 5
    again = balance(labels, rejected_by, np.random.default_rng(0))
    assert np.array_equal(keep, again)


def test_balance_fills_from_the_other_stage_when_one_is_short():
    labels = np.array([1] * 8 + [0] * 21)
    rejected_by = np.array([""] * 8 + ["coarse"] * 20 + ["fine"], dtype=object)
    keep = balance(labels, rejected_by, np.random.default_rng(0))
    negatives = keep[labels[keep] == 0]
    assert len(negatives) == 8
    assert (rejected_by[negatives] == "fine").sum() == 1
