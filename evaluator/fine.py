"""The fine model: XGBoost and an SVM over all 36 metrics; a grasp is positive when both accept.

Each model's threshold is chosen on out-of-fold training predictions: the threshold of
highest recall at which that model alone reaches the target precision (0.95 by default).
Each vote is conservative by itself, and the fine stage, which needs both, more so; the
thresholds and how often each model's vote rejects what the other accepts (``votes_``,
out of fold) are stored with the evaluator.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.utils.multiclass import check_classification_targets, type_of_target
from sklearn.utils.validation import check_is_fitted, validate_data

# Out-of-fold thresholds need folds whose training part still holds three grasps of each
# label, as the SVM's own three-fold calibration does.
MIN_PER_LABEL = 4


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


def vote_counts(
    y: np.ndarray, p_xgb: np.ndarray, p_svm: np.ndarray, xgb_threshold: float, svm_threshold: float
) -> dict:
    """How the two votes combine on labelled grasps: counts of grasps each accepts, both
    accept, one accepts while the other rejects, and each vote's precision and recall."""
    y = np.asarray(y) == 1
    xgb, svm = p_xgb >= xgb_threshold, p_svm >= svm_threshold

    def scores(accepted: np.ndarray) -> dict:
        hits = int(np.sum(accepted & y))
        return {
            "accepted": int(accepted.sum()),
            "precision": hits / max(int(accepted.sum()), 1),
            "recall": hits / max(int(y.sum()), 1),
        }

    return {
        "xgb": scores(xgb),
        "svm": scores(svm),
        "both": scores(xgb & svm),
        "xgb_accepts_svm_rejects": int(np.sum(xgb & ~svm)),
        "svm_accepts_xgb_rejects": int(np.sum(svm & ~xgb)),
    }


def _towards_half(p: np.ndarray, threshold: float) -> np.ndarray:
    """``p`` mapped monotonically onto [0, 1] with ``threshold`` at 0.5."""
    low = p / (2 * threshold) if threshold > 0 else np.ones_like(p)
    high = 0.5 + (p - threshold) / (2 * (1 - threshold)) if threshold < 1 else np.ones_like(p)
    return np.clip(np.where(p < threshold, low, high), 0.0, 1.0)


class FineModel(ClassifierMixin, BaseEstimator):
    """Two probabilistic classifiers over the metric vector that must both accept.

    Parameters
    ----------
    target_precision : float, out-of-fold precision each model's threshold must reach
    seed : int, the models' and the folds' random state

    Attributes
    ----------
    xgb_ : fitted XGBClassifier
    svm_ : fitted scikit-learn pipeline (imputer, scaler, calibrated SVC)
    xgb_threshold_, svm_threshold_ : float, acceptance thresholds on their probabilities
    votes_ : dict, out-of-fold counts of grasps each model accepts, both accept, and one
        accepts while the other rejects, with precision and recall of each vote and of both
    classes_ : (2,) the labels, 0 and 1
    """

    def __init__(self, target_precision: float = 0.95, seed: int = 0):
        self.target_precision = target_precision
        self.seed = seed

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True
        tags.classifier_tags.multi_class = False
        return tags

    def fit(self, X, y):
        X, y = validate_data(self, X, y, ensure_all_finite="allow-nan", dtype=np.float64)
        check_classification_targets(y)
        kind = type_of_target(y, input_name="y", raise_unknown=True)
        if kind != "binary":
            raise ValueError(
                f"Only binary classification is supported. The type of the target is {kind}."
            )
        self.classes_, encoded = np.unique(y, return_inverse=True)
        if len(self.classes_) < 2:
            raise ValueError("the fine model needs grasps of both labels; got 1 class")
        fewest = int(np.bincount(encoded).min())
        if fewest < MIN_PER_LABEL:
            raise ValueError(
                f"the fine model needs at least {MIN_PER_LABEL} grasps of each label to choose "
                f"its thresholds out of fold; got {fewest} of one"
            )
        folds = StratifiedKFold(
            n_splits=min(5, fewest),
            shuffle=True,
            random_state=self.seed,
        )
        thresholds, out_of_fold = [], []
        for make in (_xgb, _svm):
            oof = cross_val_predict(make(self.seed), X, encoded, cv=folds, method="predict_proba")
            thresholds.append(precision_threshold(encoded, oof[:, 1], self.target_precision))
            out_of_fold.append(oof[:, 1])
        self.xgb_threshold_, self.svm_threshold_ = thresholds
        self.votes_ = vote_counts(encoded, *out_of_fold, *thresholds)
        self.xgb_ = _xgb(self.seed).fit(X, encoded)
        self.svm_ = _svm(self.seed).fit(X, encoded)
        return self

    def model_probabilities(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Each model's probability of the positive class: ``(p_xgb, p_svm)``, (n,) each."""
        check_is_fitted(self, "xgb_")
        X = np.asarray(X, np.float64)
        if len(X) == 0:
            return np.zeros(0), np.zeros(0)
        return self.xgb_.predict_proba(X)[:, 1], self.svm_.predict_proba(X)[:, 1]

    def accept(self, p_xgb: np.ndarray, p_svm: np.ndarray) -> np.ndarray:
        """(n,) bool, both models at or above their thresholds."""
        return (p_xgb >= self.xgb_threshold_) & (p_svm >= self.svm_threshold_)

    def accept_vectors(self, X) -> np.ndarray:
        """(n,) bool, both models' verdict on metric vectors (n, 36)."""
        return self.accept(*self.model_probabilities(X))

    def predict_proba(self, X) -> np.ndarray:
        """(n, 2): the more doubtful model's probability, each model's rescaled so that its
        threshold sits at 0.5. So ``predict`` is exactly ``predict_proba(X)[:, 1] >= 0.5``,
        and the score rises with either model's confidence."""
        check_is_fitted(self, "xgb_")
        X = validate_data(self, X, reset=False, ensure_all_finite="allow-nan", dtype=np.float64)
        p_xgb, p_svm = self.model_probabilities(X)
        joint = np.minimum(
            _towards_half(p_xgb, self.xgb_threshold_), _towards_half(p_svm, self.svm_threshold_)
        )
        return np.column_stack([1.0 - joint, joint])

    def predict(self, X) -> np.ndarray:
        check_is_fitted(self, "xgb_")
        X = validate_data(self, X, reset=False, ensure_all_finite="allow-nan", dtype=np.float64)
        return self.classes_[self.accept(*self.model_probabilities(X)).astype(np.int64)]
