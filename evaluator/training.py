"""Training an evaluator from an expert set, and the evaluator comparison of the paper's Table 2."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pyarrow as pa

from gmd.evaluator.expert_set import expert_metadata, expert_metrics, retired_rule_labels
from gmd.evaluator.fine import OPERATING_POINTS, vote_counts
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


TRAIN_DOMAINS = ("all", "single", "scenes")
PAPER_LABELS = "human experts' labels of the paper's grasps (section 5.1)"


def label_source(table: pa.Table) -> dict[str, Any]:
    """Whose labels an expert set holds: rows by origin and annotator, and what they are."""
    return {
        "kind": expert_metadata(table).get("kind") or "expert set",
        "rows_by_origin": dict(Counter(table.column("origin").to_pylist()).most_common()),
        "rows_by_annotator": dict(Counter(table.column("annotator").to_pylist()).most_common()),
        "judged_rows": int(table.num_rows - table.column("judge_success_rate").null_count),
    }


def judge_threshold(table: pa.Table) -> float | None:
    """The judge's label threshold an expert set records (reference sets do), else None."""
    return expert_metadata(table).get("protocol", {}).get("success_threshold")


def _column(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)


def judge_agreement(table: pa.Table) -> dict[str, Any]:
    """How independent the judge is of the PyBullet trials, on the rows it judged: its
    label against ``sim_success`` (the nominal trial) and against ``robust_success_rate >=
    0.8`` (the noisy trials), the rank correlation of its success rate with the robust rate,
    and its agreement with any human labels present."""
    from scipy.stats import spearmanr

    threshold = judge_threshold(table)
    rate = _column(table, "judge_success_rate")
    judged = np.isfinite(rate)
    if threshold is None or not judged.any():
        return {"judged_rows": int(judged.sum())}
    judge = rate >= threshold
    robust = _column(table, "robust_success_rate")

    def agreement(other: np.ndarray) -> dict[str, Any]:
        rows = judged & np.isfinite(other)
        positive = rows & (other >= 0.5)
        return {
            "rows": int(rows.sum()),
            "agreement": float(np.mean(judge[rows] == positive[rows])) if rows.any() else None,
            "judge_positive": int(np.sum(judge & rows)),
            "other_positive": int(positive.sum()),
            "both_positive": int(np.sum(judge & positive)),
        }

    rows = judged & np.isfinite(robust)
    origins = np.asarray(table.column("origin").to_pylist(), dtype=object)
    human = judged & (origins != "reference-auto")
    labels = table.column("label").to_numpy()
    return {
        "judged_rows": int(judged.sum()),
        "threshold": threshold,
        "judge_positive_share": float(judge[judged].mean()),
        "sim_success": agreement(_column(table, "sim_success")),
        "robust_success_rate_0_8": agreement(np.where(np.isfinite(robust), robust >= 0.8, np.nan)),
        "spearman_rate_vs_robust_rate": (
            float(spearmanr(rate[rows], robust[rows]).statistic) if rows.sum() > 2 else None
        ),
        "human_rows": int(human.sum()),
        "human_agreement": (
            float(np.mean(judge[human] == (labels[human] == 1))) if human.any() else None
        ),
    }


def compare_evaluators(
    table: pa.Table,
    group_costs: dict[str, float],
    test_fraction: float = 0.3,
    seed: int = 0,
    friction: float | None = None,
    train_on: str = "all",
    **train_params,
) -> dict[str, Any]:
    """Accuracy, precision and recall on held-out objects of the coarse model, the fine model
    (both stages), an epsilon-only and a sim-success-only evaluator (Table 2 of the paper).

    Every row is scored against the expert set's own labels (``label_source`` says whose:
    for the shipped reference set, the independent MuJoCo judge's, not human labels as in
    the paper). The retired five-metric rule (with the gripper's ``friction``: by default
    the one the set records, else 0.8) is scored as a classifier beside them, named for what
    it is; the fine model's two votes are counted on the held-out rows.

    Every score is also given for the held-out single objects and scenes apart
    (``by_domain``). ``train_on`` (``all``, ``single`` or ``scenes``) trains on the training
    objects' rows of that domain only: ``single`` asks what an evaluator that never saw a
    scene does among neighbours.
    """
    if train_on not in TRAIN_DOMAINS:
        raise ValueError(f"train_on is one of {', '.join(TRAIN_DOMAINS)}, not {train_on!r}")
    if friction is None:
        params = expert_metadata(table).get("params", {})
        friction = params.get("gripper", {}).get("friction", 0.8)
    objects = np.asarray(table.column("object_id").to_pylist(), dtype=object)
    test = hold_out_objects(objects, test_fraction, seed + 1)
    scene_rows = np.array([s is not None for s in table.column("scene_id").to_pylist()])
    trained_rows = ~test & {"all": True, "single": ~scene_rows, "scenes": scene_rows}[train_on]
    train_table = table.filter(pa.array(trained_rows))
    test_table = table.filter(pa.array(test))
    evaluator = train_evaluator(train_table, group_costs, seed=seed, **train_params)
    X_train, X_test = expert_metrics(train_table), expert_metrics(test_table)
    y_train = train_table.column("label").to_numpy()
    y_test = test_table.column("label").to_numpy()
    thresholds_by_metric = {
        name: best_roc_threshold(y_train, X_train[:, METRIC_NAMES.index(metric)])
        for name, metric in (
            ("epsilon_only", "epsilon_quality"),
            ("sim_success_only", "sim_success"),
        )
    }
    rows = _scored(evaluator, X_test, y_test, thresholds_by_metric, friction)
    # Single objects and scenes apart: an evaluator good on one may be poor on the other.
    in_scene = scene_rows[test]
    by_domain = {
        domain: _scored(evaluator, X_test[chosen], y_test[chosen], thresholds_by_metric, friction)
        for domain, chosen in (("single", ~in_scene), ("scenes", in_scene))
        if chosen.any()
    }
    p_xgb, p_svm = evaluator.fine_.model_probabilities(X_test)
    thresholds = evaluator.thresholds
    return {
        "benchmark": "evaluator comparison",
        "labels": label_source(table),
        "paper_labels": PAPER_LABELS,
        "train_on": train_on,
        "train_objects": sorted(set(objects[trained_rows])),
        "test_objects": sorted(set(objects[test])),
        "paper_accuracy_percent": {
            "coarse": 94.1,
            "fine": 99.5,
            "epsilon_only": 69.3,
            "sim_success_only": 67.6,
        },
        "evaluators": rows,
        "by_domain": by_domain,
        "fine_thresholds": thresholds,
        "fine_votes_held_out": vote_counts(
            y_test, p_xgb, p_svm, thresholds["xgb"], thresholds["svm"]
        ),
        "judge_agreement": judge_agreement(table),
    }


def _scored(
    evaluator: Evaluator,
    X: np.ndarray,
    y: np.ndarray,
    thresholds_by_metric: dict[str, float],
    friction: float,
) -> dict[str, dict[str, float]]:
    """Every compared evaluator's scores on the rows ``X``, ``y``: both stages, the fine
    verdict at each operating point the evaluator offers, the single-metric evaluators at
    their training thresholds and the retired rule."""
    rows = {
        "coarse": classification_scores(y, evaluator.coarse(X)),
        "fine": classification_scores(y, evaluator.predict(X)),
    }
    for point in OPERATING_POINTS[1:]:
        if point in (evaluator.fine_.operating_points_ or {}):
            label = evaluator.decide(X, operating_point=point).label
            rows[f"fine_at_{point}"] = classification_scores(y, label)
    for name, metric in (("epsilon_only", "epsilon_quality"), ("sim_success_only", "sim_success")):
        threshold = thresholds_by_metric[name]
        scores = np.nan_to_num(X[:, METRIC_NAMES.index(metric)], nan=-np.inf)
        rows[name] = {**classification_scores(y, scores >= threshold), "threshold": threshold}
    metrics = {name: X[:, i] for i, name in enumerate(METRIC_NAMES)}
    rows["retired_metric_rule"] = classification_scores(y, retired_rule_labels(metrics, friction))
    return rows
