"""What the evaluator decides over, and what it returns.

The evaluator never computes a metric itself: it asks a ``MetricSource`` for a group's
values on some candidates (the worker pipeline's ``MetricStore``, which computes them where
missing) or for every metric of some candidates (the fill-in). A ``MatrixSource`` serves
metric vectors that are already known, such as those a client sends to ``/v1/evaluate``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from gmd.schema.metrics import METRIC_GROUPS, METRIC_NAMES

COARSE, FINE, PROVISIONAL = "coarse", "fine", "provisional"
# Passed the coarse tree but left out of the job's fill-in budget: no label, never kept.
UNLABELLED = "unlabelled"
# The shipped evaluator's name; "provisional" names the rule used without an evaluator
# (``gmd.evaluator.registry`` resolves both and the installed ones).
DEFAULT_EVALUATOR = "default"


@runtime_checkable
class MetricSource(Protocol):
    """The metrics of ``len(source)`` candidates, computed on demand."""

    def __len__(self) -> int: ...

    def group_values(self, group: str, indices: np.ndarray) -> dict[str, np.ndarray]:
        """The metrics of ``group`` for ``indices``, each (len(indices),) float64."""
        ...

    def complete(self, indices: np.ndarray) -> np.ndarray:
        """(len(indices), 36) float64, every metric of those candidates in registry order."""
        ...


@runtime_checkable
class SettlingSource(MetricSource, Protocol):
    """A source that runs a grasp's noisy trials only until its verdict is settled."""

    def complete_until_settled(
        self, indices: np.ndarray, accept: Callable[[np.ndarray], np.ndarray]
    ) -> np.ndarray:
        """(len(indices), 36) like ``complete``; ``accept`` maps (m, 36) metric vectors to
        (m,) verdicts, and a grasp's noisy trials stop once no outcome left changes it."""
        ...


@runtime_checkable
class FillIn(Protocol):
    """Which coarse positives get every metric and the fine stage's verdict, round by round:
    the job's budget, spent where positives are likely (``gmd.workers.fill_in``)."""

    def next_round(
        self, passed: np.ndarray, prior: np.ndarray, filled: np.ndarray, labels: np.ndarray
    ) -> np.ndarray:
        """The next grasps to fill in, none of them filled before; empty to stop.

        Parameters
        ----------
        passed : (m,) int64, sorted, the candidates the coarse tree passed
        prior : (m,) float64, the fine stage's joint score on what the coarse walk already
            knows of each (its metrics, the rest missing), in [0, 1]; 0.5 is the fine
            stage's threshold on full vectors
        filled : (k,) int64, the grasps filled in so far, in order
        labels : (k,) int8, their labels, 1 = positive
        """
        ...


@dataclass(frozen=True)
class ChosenFillIn:
    """A fill-in decided in advance: ``chosen`` (indices among the coarse positives), in
    one round."""

    chosen: np.ndarray

    def next_round(self, passed, prior, filled, labels) -> np.ndarray:
        return np.asarray(self.chosen, np.int64) if len(filled) == 0 else np.zeros(0, np.int64)


class MatrixSource:
    """A metric source over known vectors: ``X`` (n, 36) float64, NaN where unknown."""

    def __init__(self, X: np.ndarray):
        X = np.asarray(X, np.float64)
        if X.ndim != 2 or X.shape[1] != len(METRIC_NAMES):
            raise ValueError(f"metric vectors must be (n, {len(METRIC_NAMES)}), got {X.shape}")
        self.X = X
        self._columns = {name: i for i, name in enumerate(METRIC_NAMES)}

    def __len__(self) -> int:
        return len(self.X)

    def group_values(self, group: str, indices: np.ndarray) -> dict[str, np.ndarray]:
        return {name: self.X[indices, self._columns[name]] for name in METRIC_GROUPS[group]}

    def complete(self, indices: np.ndarray) -> np.ndarray:
        return self.X[np.asarray(indices, np.int64)]


def as_source(metrics: MetricSource | np.ndarray) -> MetricSource:
    """A metric source for a source or for an (n, 36) matrix of metric vectors."""
    return metrics if isinstance(metrics, MetricSource) else MatrixSource(metrics)


@dataclass(frozen=True)
class Decision:
    """The labels of ``n`` candidates and how they were reached.

    Attributes
    ----------
    label : (n,) int8, 1 = positive
    stage : (n,) object, what decided: "coarse" (rejected by the tree), "fine" (passed the
        tree, then judged by XGBoost and the SVM), "provisional" (the rule without an
        evaluator) or "unlabelled" (passed the tree, left out of the fill-in budget: label
        0 but no verdict, never kept)
    rejected_by : (n,) object, for each negative the step that rejected it, "coarse" (the
        cheap screen) or "fine" (the expensive one), which balancing draws from; "" for
        positives and unlabelled grasps
    p_xgb, p_svm : (n,) float64, the fine models' probabilities, NaN where not asked
    requested : Counter group -> distinct candidates the decision asked that group for
    quality : (n,) float64, the calibrated success probability of each grasp the fine
        stage judged, NaN elsewhere (and for evaluators without a calibration)
    """

    label: np.ndarray
    stage: np.ndarray
    rejected_by: np.ndarray
    p_xgb: np.ndarray
    p_svm: np.ndarray
    requested: Counter[str] = field(default_factory=Counter)
    quality: np.ndarray | None = None

    def __post_init__(self):
        if self.quality is None:
            object.__setattr__(self, "quality", np.full(len(self.label), np.nan))

    def __len__(self) -> int:
        return len(self.label)
