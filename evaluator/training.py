"""Training both stages from an expert set, and the evaluator comparison of the paper's Table 2."""

from __future__ import annotations

import datetime
from typing import Any

import numpy as np
import pyarrow as pa

from gmd.evaluator.expert import expert_metrics
from gmd.evaluator.fine import FineModel
from gmd.evaluator.model import Evaluator, new_tree
from gmd.evaluator.tree import LEAF
from gmd.schema.metrics import METRIC_NAMES


def split_by_object(object_ids: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """(n,) bool, True for rows of a random ``fraction`` of the objects (at least one)."""
    objects = np.unique(object_ids)
    rng = np.random.default_rng(seed)
    count = min(len(objects) - 1, max(1, round(fraction * len(objects))))
    chosen = rng.choice(objects, size=count, replace=False)
    return np.isin(object_ids, chosen)


def _scores(y: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    y, predicted = np.asarray(y) == 1, np.asarray(predicted) == 1
    tp = int(np.sum(y & predicted))
    return {
        "accuracy": float(np.mean(y == predicted)),
        "precision": tp / max(int(predicted.sum()), 1),
        "recall": tp / max(int(y.sum()), 1),
        "n": len(y),
    }


def train_evaluator(
    table: pa.Table,
    group_costs: dict[str, float],
    omega: float = 0.5,
    target_recall: float = 0.99,
    target_precision: float = 0.95,
    max_depth: int = 8,
    min_samples_leaf: int = 5,
    prune_fraction: float = 0.25,
    seed: int = 0,
) -> Evaluator:
    """Fit the coarse tree, prune it for recall on held-out objects, fit the fine model.

    Parameters
    ----------
    table : expert set (``EXPERT_SCHEMA``) with all 36 metrics computed
    group_costs : seconds per candidate of each metric group
    """
    X = expert_metrics(table)
    y = table.column("label").to_numpy().astype(np.int64)
    objects = np.asarray(table.column("object_id").to_pylist(), dtype=object)
    if len(np.unique(y)) < 2:
        raise ValueError("the expert set needs both positive and negative grasps")
    if len(np.unique(objects)) < 2:
        raise ValueError("the expert set needs grasps of at least two objects")
    held = split_by_object(objects, prune_fraction, seed)
    if len(np.unique(y[~held])) < 2 or not (y[held] == 1).any():
        held = np.zeros(len(y), bool)  # too few objects to hold some out: prune on training
        prune_rows = slice(None)
    else:
        prune_rows = held
    tree = new_tree(group_costs, omega, max_depth=max_depth, min_samples_leaf=min_samples_leaf)
    tree.fit(X[~held], y[~held])
    tree.prune_for_recall(X[prune_rows], y[prune_rows], target_recall)
    # The fine model learns from every expert grasp, not only those the coarse stage
    # passes: exhaustive runs and `gmd bench lazy` judge it on every candidate, and a model
    # that never saw the easy negatives accepts some of them.
    passed = tree.predict(X) == 1
    fine = FineModel.fit(X, y, target_precision, seed)
    nodes = tree.tree_
    reachable = _reachable(nodes)
    used = sorted({tree.feature_groups_[f] for f in nodes["feature"][reachable] if f != LEAF})
    report = {
        "trained": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "rows": int(len(y)),
        "positives": int(y.sum()),
        "objects": int(len(np.unique(objects))),
        "pruning_objects": int(len(np.unique(objects[held]))),
        "omega": omega,
        "target_recall": target_recall,
        "pruning_recall": tree.recall_,
        "leaves_turned_positive": tree.pruned_leaves_,
        "tree_nodes": int(len(reachable)),
        "groups_in_tree": used,
        "coarse_pass_rate": float(passed.mean()),
        "target_precision": target_precision,
        "fine_training_rows": int(len(y)),
        "training_scores": {
            "coarse": _scores(y, passed),
            "fine": _scores(y, passed & fine.accept(*_probabilities_or_zero(fine, X, passed))),
        },
    }
    return Evaluator(tree, fine, dict(group_costs), report)


def _probabilities_or_zero(fine: FineModel, X: np.ndarray, rows: np.ndarray):
    p_xgb, p_svm = np.zeros(len(X)), np.zeros(len(X))
    p_xgb[rows], p_svm[rows] = fine.probabilities(X[rows])
    return p_xgb, p_svm


def _reachable(nodes: dict[str, np.ndarray]) -> np.ndarray:
    seen, todo = [], [0]
    while todo:
        node = todo.pop()
        seen.append(node)
        if nodes["feature"][node] != LEAF:
            todo += [int(nodes["left"][node]), int(nodes["right"][node])]
    return np.array(sorted(seen))


def best_roc_threshold(y: np.ndarray, scores: np.ndarray) -> float:
    """Threshold maximising Youden's J (true-positive rate − false-positive rate)."""
    scores = np.nan_to_num(np.asarray(scores, np.float64), nan=-np.inf)
    candidates = np.unique(scores[np.isfinite(scores)])
    if len(candidates) == 0:
        return 0.0
    y = np.asarray(y) == 1
    best, best_j = candidates[0], -np.inf
    for t in candidates:
        predicted = scores >= t
        j = predicted[y].mean() - predicted[~y].mean() if y.any() and (~y).any() else 0.0
        if j > best_j:
            best, best_j = t, j
    return float(best)


def compare_evaluators(
    table: pa.Table,
    group_costs: dict[str, float],
    test_fraction: float = 0.3,
    seed: int = 0,
    **train_params,
) -> dict[str, Any]:
    """Accuracy, precision and recall on held-out objects of the coarse model, the fine model
    (both stages), an epsilon-only and a sim-success-only evaluator (Table 2 of the paper)."""
    objects = np.asarray(table.column("object_id").to_pylist(), dtype=object)
    test = split_by_object(objects, test_fraction, seed + 1)
    train_table = table.filter(pa.array(~test))
    test_table = table.filter(pa.array(test))
    evaluator = train_evaluator(train_table, group_costs, seed=seed, **train_params)
    X_train, X_test = expert_metrics(train_table), expert_metrics(test_table)
    y_train = train_table.column("label").to_numpy()
    y_test = test_table.column("label").to_numpy()
    rows = {
        "coarse": _scores(y_test, evaluator.coarse(X_test)),
        "fine": _scores(y_test, evaluator.decide(X_test)["label"]),
    }
    for name, metric in (("epsilon_only", "epsilon_quality"), ("sim_success_only", "sim_success")):
        column = METRIC_NAMES.index(metric)
        threshold = best_roc_threshold(y_train, X_train[:, column])
        scores = np.nan_to_num(X_test[:, column], nan=-np.inf)
        rows[name] = {**_scores(y_test, scores >= threshold), "threshold": threshold}
    return {
        "benchmark": "evaluator comparison",
        "train_objects": sorted(set(objects[~test])),
        "test_objects": sorted(set(objects[test])),
        "paper_accuracy_percent": {
            "coarse": 94.1,
            "fine": 99.5,
            "epsilon_only": 69.3,
            "sim_success_only": 67.6,
        },
        "evaluators": rows,
    }
