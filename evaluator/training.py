"""Training an evaluator from an expert set, and the evaluator comparison of the paper's Table 2."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from gmd.evaluator.expert_set import expert_metrics
from gmd.evaluator.model import Evaluator, classification_scores, hold_out_objects
from gmd.schema.metrics import METRIC_NAMES


def train_evaluator(table: pa.Table, group_costs: dict[str, float], **params) -> Evaluator:
    """An ``Evaluator(group_costs, **params)`` fitted on an expert set.

    Parameters
    ----------
    table : expert set (``EXPERT_SCHEMA``) with all 36 metrics computed
    group_costs : seconds per candidate of each metric group
    params : the evaluator's other parameters (omega, target_recall, target_precision, ...)
    """
    objects = np.asarray(table.column("object_id").to_pylist(), dtype=object)
    labels = table.column("label").to_numpy()
    return Evaluator(group_costs, **params).fit(expert_metrics(table), labels, groups=objects)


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
    test = hold_out_objects(objects, test_fraction, seed + 1)
    train_table = table.filter(pa.array(~test))
    test_table = table.filter(pa.array(test))
    evaluator = train_evaluator(train_table, group_costs, seed=seed, **train_params)
    X_train, X_test = expert_metrics(train_table), expert_metrics(test_table)
    y_train = train_table.column("label").to_numpy()
    y_test = test_table.column("label").to_numpy()
    rows = {
        "coarse": classification_scores(y_test, evaluator.coarse(X_test)),
        "fine": classification_scores(y_test, evaluator.predict(X_test)),
    }
    for name, metric in (("epsilon_only", "epsilon_quality"), ("sim_success_only", "sim_success")):
        column = METRIC_NAMES.index(metric)
        threshold = best_roc_threshold(y_train, X_train[:, column])
        scores = np.nan_to_num(X_test[:, column], nan=-np.inf)
        rows[name] = {**classification_scores(y_test, scores >= threshold), "threshold": threshold}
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
