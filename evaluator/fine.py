"""The fine model: XGBoost and an SVM over all 36 metrics; a grasp is positive when both accept.

Each model's threshold is chosen on out-of-fold training predictions as the lowest that
still reaches the target precision, so the fine stage is precise by construction on the
data it learnt from; the thresholds are stored with the evaluator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _xgb(seed: int):
    try:
        from xgboost import XGBClassifier
    except ImportError as error:  # pragma: no cover - xgboost is a core dependency
        raise ImportError("the fine model needs the 'xgboost' package") from error
    return XGBClassifier(
        n_estimators=200,
        max_depth=4,
        learning_rate=0.1,
        subsample=0.9,
        tree_method="hist",
        n_jobs=1,
        random_state=seed,
    )


def _svm(seed: int):
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.impute import SimpleImputer
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    # Metrics undefined for a grasp are NaN: impute the median and keep a missing flag.
    return make_pipeline(
        SimpleImputer(strategy="median", add_indicator=True, keep_empty_features=True),
        StandardScaler(),
        # Platt-style probabilities from held-out folds (scikit-learn's replacement for the
        # deprecated SVC(probability=True)).
        CalibratedClassifierCV(SVC(C=3.0, gamma="scale", random_state=seed), cv=3, ensemble=False),
    )


def precision_threshold(y: np.ndarray, scores: np.ndarray, target: float) -> float:
    """Lowest score threshold whose precision on (y, scores) is at least ``target``.

    Falls back to the threshold of best precision when no threshold reaches the target.
    """
    order = np.argsort(-scores, kind="stable")
    s, hits = scores[order], np.asarray(y)[order] == 1
    precision = np.cumsum(hits) / np.arange(1, len(s) + 1)
    # Only thresholds between distinct scores are realisable.
    last_of_run = np.r_[s[1:] < s[:-1], True]
    ok = np.flatnonzero(last_of_run & (precision >= target))
    if len(ok):
        return float(s[ok[-1]])
    return float(s[np.flatnonzero(last_of_run)[np.argmax(precision[last_of_run])]])


@dataclass
class FineModel:
    """Two probabilistic classifiers over the metric vector and their acceptance thresholds."""

    xgb: object
    svm: object
    xgb_threshold: float
    svm_threshold: float

    @classmethod
    def fit(cls, X: np.ndarray, y: np.ndarray, target_precision: float = 0.95, seed: int = 0):
        from sklearn.model_selection import StratifiedKFold, cross_val_predict

        y = np.asarray(y, np.int64)
        folds = StratifiedKFold(
            n_splits=min(5, int(np.bincount(y).min())), shuffle=True, random_state=seed
        )
        thresholds = []
        for make in (_xgb, _svm):
            oof = cross_val_predict(make(seed), X, y, cv=folds, method="predict_proba")[:, 1]
            thresholds.append(precision_threshold(y, oof, target_precision))
        return cls(_xgb(seed).fit(X, y), _svm(seed).fit(X, y), *thresholds)

    def probabilities(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(X) == 0:
            return np.zeros(0), np.zeros(0)
        return self.xgb.predict_proba(X)[:, 1], self.svm.predict_proba(X)[:, 1]

    def accept(self, p_xgb: np.ndarray, p_svm: np.ndarray) -> np.ndarray:
        return (p_xgb >= self.xgb_threshold) & (p_svm >= self.svm_threshold)
