"""The fine model: XGBoost and an SVM over all 36 metrics; a grasp is positive when both accept.

Each model's threshold is chosen on out-of-fold training predictions: the threshold of
highest recall at which that model alone reaches the target precision (0.95 by default).
Each vote is conservative by itself, and the fine stage, which needs both, more so; the
thresholds and how often each model's vote rejects what the other accepts (``votes_``,
out of fold) are stored with the evaluator.

The two probabilities also combine into one graded score, ``quality``: their mean mapped by
an isotonic regression onto the expert labels' success rate, fitted on out-of-fold
probabilities (whole objects held out when the objects are known), so a quality of 0.7 means
that about 70 % of such grasps succeed in the judge's hands. Its reliability table and
calibration error are measured out of fold as well (the isotonic map itself fitted on the
other folds), and its operating points (``OPERATING_POINTS``) are thresholds on it.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.isotonic import IsotonicRegression
from sklearn.model_selection import GroupKFold, StratifiedKFold, cross_val_predict
from sklearn.utils.multiclass import check_classification_targets, type_of_target
from sklearn.utils.validation import check_is_fitted, validate_data

# Out-of-fold thresholds need folds whose training part still holds three grasps of each
# label, as the SVM's own three-fold calibration does.
MIN_PER_LABEL = 4
# How a grasp's fine verdict is reached: "votes", both models at their own precision
# thresholds (the rule before issue 31); "precision", the calibrated quality at the lowest
# threshold whose out-of-fold precision reaches the target; "training", the quality
# threshold at which the share accepted out of fold equals the expert set's positive rate
# (as many positives as the judge finds, for detector training).
OPERATING_POINTS = ("votes", "precision", "training")
RELIABILITY_BINS = 10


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


def reliability_table(y: np.ndarray, quality: np.ndarray, bins: int = RELIABILITY_BINS) -> dict:
    """Equal-width bins of ``quality`` over [0, 1]: per bin the grasps, their mean quality and
    their labels' success rate; and the expected calibration error (the grasp-weighted mean
    gap between the two)."""
    y, quality = np.asarray(y, np.float64), np.asarray(quality, np.float64)
    index = np.minimum((quality * bins).astype(np.int64), bins - 1)
    rows, gap = [], 0.0
    for b in range(bins):
        inside = index == b
        n = int(inside.sum())
        mean_quality = float(quality[inside].mean()) if n else None
        success = float(y[inside].mean()) if n else None
        if n:
            gap += n * abs(mean_quality - success)
        rows.append(
            {
                "low": b / bins,
                "high": (b + 1) / bins,
                "grasps": n,
                "quality": mean_quality,
                "success": success,
            }
        )
    return {"bins": rows, "calibration_error": gap / max(len(y), 1)}


def _accepted_scores(y: np.ndarray, accepted: np.ndarray) -> dict:
    hits = int(np.sum(accepted & (np.asarray(y) == 1)))
    return {
        "accepted": int(accepted.sum()),
        "precision": hits / max(int(accepted.sum()), 1),
        "recall": hits / max(int(np.sum(np.asarray(y) == 1)), 1),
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
    calibration_ : (xs, ys) float64 arrays, the isotonic map from the models' mean
        probability to the quality (linear between its points, clipped at the ends)
    operating_points_ : dict point -> quality threshold ("precision", "training")
    operating_points_report_ : dict point -> out-of-fold accepted, precision, recall
    reliability_ : dict, the out-of-fold reliability table and calibration error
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

    def fit(self, X, y, groups=None):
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
        self._calibrate(X, encoded, groups, folds, out_of_fold)
        self.xgb_ = _xgb(self.seed).fit(X, encoded)
        self.svm_ = _svm(self.seed).fit(X, encoded)
        return self

    def _calibrate(self, X, y, groups, folds, out_of_fold) -> None:
        """``calibration_``, ``operating_points_`` and ``reliability_`` (class docstring)."""
        if groups is not None and len(np.unique(groups)) >= 2:
            # Held-out objects: the calibration a new object's grasps get.
            by_object = list(GroupKFold(min(5, len(np.unique(groups)))).split(X, y, groups))
            out_of_fold = [
                cross_val_predict(make(self.seed), X, y, cv=by_object, method="predict_proba")[:, 1]
                for make in (_xgb, _svm)
            ]
            splits = by_object
        else:
            splits = list(folds.split(X, y))
        joint = (out_of_fold[0] + out_of_fold[1]) / 2
        isotonic = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(joint, y)
        self.calibration_ = (
            np.asarray(isotonic.X_thresholds_, np.float64),
            np.asarray(isotonic.y_thresholds_, np.float64),
        )
        held_out = np.zeros(len(y))
        for train, test in splits:
            fold = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip")
            held_out[test] = fold.fit(joint[train], y[train]).predict(joint[test])
        self.reliability_ = reliability_table(y, held_out)
        accepted = int(round(y.mean() * len(y)))
        training = float(np.sort(held_out)[::-1][max(accepted, 1) - 1])
        # Where the target precision is out of reach out of fold, precision_threshold falls
        # back to the point of best precision, which can lie below the training point; a
        # precision point never accepts more than the training point.
        precision = max(precision_threshold(y, held_out, self.target_precision), training)
        self.operating_points_ = {"precision": precision, "training": training}
        self.operating_points_report_ = {
            name: _accepted_scores(y, held_out >= threshold)
            for name, threshold in self.operating_points_.items()
        }

    def quality(self, p_xgb: np.ndarray, p_svm: np.ndarray) -> np.ndarray:
        """(n,) the calibrated success probability of grasps with these model probabilities;
        NaN for an evaluator saved without a calibration."""
        calibration = getattr(self, "calibration_", None)
        if calibration is None:
            return np.full(len(p_xgb), np.nan)
        return np.interp((np.asarray(p_xgb) + np.asarray(p_svm)) / 2, *calibration)

    def accept_at(self, p_xgb: np.ndarray, p_svm: np.ndarray, point: str) -> np.ndarray:
        """(n,) bool, the verdict at the operating point ``point`` (``OPERATING_POINTS``)."""
        self.check_operating_point(point)
        if point == "votes":
            return self.accept(p_xgb, p_svm)
        return self.quality(p_xgb, p_svm) >= self.operating_points_[point]

    def check_operating_point(self, point: str) -> None:
        """Raise ValueError, saying what to do, unless this model offers ``point``: every
        model has ``votes``; ``precision`` and ``training`` need a calibration (models saved
        before issue 31 have none)."""
        if point not in OPERATING_POINTS:
            raise ValueError(f"operating point {point!r}: choose one of {OPERATING_POINTS}")
        if point != "votes" and getattr(self, "operating_points_", None) is None:
            raise ValueError(
                f"this evaluator has no calibrated quality, so no {point!r} operating point: "
                "train it again (gmd train-evaluator) or use the 'votes' point"
            )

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
