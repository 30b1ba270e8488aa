"""The two-stage evaluator, its lazy decision, and its directory on disk in safe formats only.

``Evaluator`` is a scikit-learn classifier over the 36 metrics: ``fit`` trains the coarse
cost-sensitive tree (pruned for recall on held-out objects) and the fine model, and
``decide`` makes the whole two-stage decision over a ``MetricSource``, asking for a metric
group only for the candidates that need it.

An evaluator directory holds ``manifest.json`` (version, metric list, group costs,
thresholds, training report, the sha256 of every file and a content hash over them),
``coarse_tree.npz`` (plain arrays, read with ``allow_pickle=False``), ``fine_xgb.json``
(XGBoost's own JSON) and ``fine_svm.skops`` (skops, which rebuilds only the types it is
allowed to). Loading checks every hash, refuses any file the manifest does not list, and
never unpickles. The SVM file may hold exactly the types the fine model's training builds
(``SVM_TYPES``, recorded in the manifest as ``svm_types`` when it is saved): a hand-made
directory whose hashes match its own files still cannot make the loader build anything
else, such as a ``FunctionTransformer`` around ``builtins.exec``.
"""

from __future__ import annotations

import datetime
import json
from collections import Counter
from pathlib import Path

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted

from gmd.evaluator.decision import (
    COARSE,
    FINE,
    UNLABELLED,
    Decision,
    FillIn,
    MetricSource,
    SettlingSource,
    as_source,
)
from gmd.evaluator.directory import (
    FORMAT_VERSION,
    MANIFEST,
    SVM_FILE,
    SVM_TYPES,
    TREE_ARRAYS,
    TREE_FILE,
    XGB_FILE,
    EvaluatorError,
    calibration_entry,
    content_hash,
    load_svm,
    skops_types,
    verified_manifest,
)
from gmd.evaluator.fine import FineModel
from gmd.evaluator.lazy import walk
from gmd.evaluator.tree import LEAF, CostSensitiveTreeClassifier
from gmd.schema.files import sha256_file, staged
from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES, METRIC_TO_GROUP

FEATURE_GROUPS = [METRIC_TO_GROUP[name] for name in METRIC_NAMES]
GROUP_REQUIRES = {name: spec.requires for name, spec in GROUP_SPECS.items()}
# The shake group runs the nominal trial on the way (gmd.workers.metrics).
GROUP_YIELDS = {"shake": ("trial",)}


def new_tree(group_costs: dict[str, float], omega: float = 1.0, **params):
    """A coarse tree over the 36 metrics that knows their groups and costs."""
    return CostSensitiveTreeClassifier(
        feature_groups=FEATURE_GROUPS,
        group_costs=dict(group_costs),
        group_requires=GROUP_REQUIRES,
        group_yields=GROUP_YIELDS,
        omega=omega,
        **params,
    )


def hold_out_objects(objects: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """(n,) bool, True for the rows of a random ``fraction`` of the objects (at least one,
    never all), drawn with scikit-learn's ``GroupShuffleSplit``."""
    from sklearn.model_selection import GroupShuffleSplit

    n_objects = len(np.unique(objects))
    if n_objects < 2:
        raise ValueError("holding objects out needs at least two objects")
    count = min(n_objects - 1, max(1, round(fraction * n_objects)))
    split = GroupShuffleSplit(n_splits=1, test_size=count, random_state=seed)
    _, held = next(split.split(np.zeros(len(objects)), groups=objects))
    mask = np.zeros(len(objects), bool)
    mask[held] = True
    return mask


def classification_scores(y: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    y, predicted = np.asarray(y) == 1, np.asarray(predicted) == 1
    tp = int(np.sum(y & predicted))
    return {
        "accuracy": float(np.mean(y == predicted)),
        "precision": tp / max(int(predicted.sum()), 1),
        "recall": tp / max(int(y.sum()), 1),
        "n": len(y),
    }


class Evaluator(ClassifierMixin, BaseEstimator):
    """Coarse cost-sensitive tree, then XGBoost and SVM that must both accept.

    Parameters
    ----------
    group_costs : dict group -> seconds per candidate (``gmd bench metrics``)
    omega : float, the tree's cost penalty weight (0 = plain C4.5)
    target_recall : float, held-out recall the coarse tree is pruned to
    target_precision : float, out-of-fold precision of each fine model's threshold
    max_depth, min_samples_leaf : int, the tree's size
    prune_fraction : float, share of the objects held out for pruning
    seed : int

    Attributes
    ----------
    tree_ : CostSensitiveTreeClassifier, fitted and pruned for recall; class 1 = positive
    fine_ : FineModel
    report_ : dict, the training report
    evaluator_id_, content_hash_ : str, identity once saved or loaded ("unsaved", "")
    """

    def __init__(
        self,
        group_costs: dict[str, float] | None = None,
        omega: float = 0.5,
        target_recall: float = 0.99,
        target_precision: float = 0.95,
        max_depth: int = 8,
        min_samples_leaf: int = 5,
        prune_fraction: float = 0.25,
        seed: int = 0,
    ):
        self.group_costs = group_costs
        self.omega = omega
        self.target_recall = target_recall
        self.target_precision = target_precision
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.prune_fraction = prune_fraction
        self.seed = seed

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True
        return tags

    # -- training ------------------------------------------------------------------------

    def fit(self, X, y, groups=None):
        """Fit the coarse tree, prune it for recall on held-out objects, fit the fine model.

        Parameters
        ----------
        X : (n, 36) float64, metric vectors in registry order, NaN where undefined
        y : (n,) 0/1 labels
        groups : (n,) object ids; pruning holds whole objects out (default: every row is
            its own object)
        """
        X = np.asarray(X, np.float64)
        y = np.asarray(y).astype(np.int64)
        objects = np.arange(len(y)) if groups is None else np.asarray(groups, dtype=object)
        if X.ndim != 2 or X.shape[1] != len(METRIC_NAMES):
            raise ValueError(f"the evaluator learns from (n, {len(METRIC_NAMES)}) metric vectors")
        if len(np.unique(y)) < 2:
            raise ValueError("the expert set needs both positive and negative grasps")
        if len(np.unique(objects)) < 2:
            raise ValueError("the expert set needs grasps of at least two objects")
        costs = dict(self.group_costs or {})
        held = hold_out_objects(objects, self.prune_fraction, self.seed)
        if len(np.unique(y[~held])) < 2 or not (y[held] == 1).any():
            held = np.zeros(len(y), bool)  # too few objects to hold some out: prune on training
            prune_rows = slice(None)
        else:
            prune_rows = held
        tree = new_tree(
            costs, self.omega, max_depth=self.max_depth, min_samples_leaf=self.min_samples_leaf
        )
        tree.fit(X[~held], y[~held])
        tree.prune_for_recall(X[prune_rows], y[prune_rows], self.target_recall)
        # The fine model learns from every expert grasp, not only those the coarse stage
        # passes: exhaustive runs and `gmd bench lazy` judge it on every candidate, and a
        # model that never saw the easy negatives accepts some of them.
        fine = FineModel(self.target_precision, self.seed).fit(X, y, groups=objects)
        self.tree_, self.fine_, self.classes_ = tree, fine, np.array([0, 1])
        self.n_features_in_ = X.shape[1]
        self.evaluator_id_, self.content_hash_ = "unsaved", ""
        passed = self.coarse(X)
        reachable = _reachable(tree.tree_)
        used = sorted(
            {tree.feature_groups_[f] for f in tree.tree_["feature"][reachable] if f != LEAF}
        )
        self.report_ = {
            "trained": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "rows": int(len(y)),
            "positives": int(y.sum()),
            "objects": int(len(np.unique(objects))),
            "pruning_objects": int(len(np.unique(objects[held]))),
            "omega": self.omega,
            "target_recall": self.target_recall,
            "pruning_recall": tree.recall_,
            "leaves_turned_positive": tree.pruned_leaves_,
            "tree_nodes": int(len(reachable)),
            "groups_in_tree": used,
            "coarse_pass_rate": float(passed.mean()),
            "target_precision": self.target_precision,
            "fine_thresholds": {"xgb": fine.xgb_threshold_, "svm": fine.svm_threshold_},
            # Out of fold: how often each model's vote overrules the other's acceptance.
            "fine_votes": fine.votes_,
            # The graded quality: its out-of-fold reliability (whole objects held out) and
            # what each operating point accepts there.
            "quality_reliability": fine.reliability_,
            "operating_points": fine.operating_points_,
            "operating_points_out_of_fold": fine.operating_points_report_,
            "fine_training_rows": int(len(y)),
            "training_scores": {
                "coarse": classification_scores(y, passed),
                "fine": classification_scores(y, self.decide(X).label),
            },
        }
        return self

    # -- deciding ------------------------------------------------------------------------

    def coarse(self, X: np.ndarray) -> np.ndarray:
        """(n,) bool, the coarse stage's verdict on full metric vectors (n, 36)."""
        check_is_fitted(self, "tree_")
        return self.tree_.predict(X) == 1

    def check_operating_point(self, operating_point: str) -> None:
        """ValueError unless this evaluator can label at ``operating_point``
        (``fine.OPERATING_POINTS``; the quality points need a calibration): a job checks
        it before its first object."""
        check_is_fitted(self, "fine_")
        self.fine_.check_operating_point(operating_point)

    def decide(
        self,
        metrics: MetricSource | np.ndarray,
        fill_in: FillIn | None = None,
        sequential: bool = True,
        operating_point: str = "votes",
    ) -> Decision:
        """Both stages over a metric source, or over known metric vectors (n, 36).

        The candidates walk the coarse tree level by level and a metric group is asked for
        only where a node needs it. The candidates the tree passes get every metric (the
        supplementary fill-in) and are judged by the fine model: all of them, or those
        ``fill_in`` picks round by round (given the fine stage's score on what the walk
        already knows of each, and the labels of the rounds before), the others left
        ``UNLABELLED``. With ``sequential``, a source that can run its noisy trials one draw
        at a time (``SettlingSource``, the worker's store) stops them for a grasp once its
        verdict is settled. ``operating_point`` (``fine.OPERATING_POINTS``) is the fine verdict's
        rule: the two votes, or a threshold on the calibrated quality.
        """
        check_is_fitted(self, "tree_")
        self.check_operating_point(operating_point)
        fine = self.fine_

        def accept_vectors(vectors: np.ndarray) -> np.ndarray:
            return fine.accept_at(*fine.model_probabilities(vectors), operating_point)

        source = as_source(metrics)
        n = len(source)
        walked = walk(self.tree_, list(METRIC_NAMES), FEATURE_GROUPS, n, source.group_values)
        coarse_positive = np.flatnonzero(walked.label == 1)
        p_xgb, p_svm = np.full(n, np.nan), np.full(n, np.nan)
        label = np.zeros(n, np.int8)
        filled = np.zeros(0, np.int64)
        if fill_in is None:
            prior, batch = None, coarse_positive
        else:
            prior = self.prior(source, walked.asked, coarse_positive)
            batch = np.asarray(fill_in.next_round(coarse_positive, prior, filled, label[filled]))
        while len(batch):
            batch = batch.astype(np.int64)
            if (
                not np.isin(batch, coarse_positive).all()
                or np.isin(batch, filled).any()
                or len(np.unique(batch)) < len(batch)
            ):
                raise ValueError(
                    "fill_in may choose only among the grasps the coarse tree passed, each once"
                )
            if sequential and isinstance(source, SettlingSource):
                vectors = source.complete_until_settled(batch, accept_vectors)
            else:
                vectors = source.complete(batch)
            p_xgb[batch], p_svm[batch] = self.fine_.model_probabilities(vectors)
            label[batch] = fine.accept_at(p_xgb[batch], p_svm[batch], operating_point)
            filled = np.concatenate([filled, batch])
            if fill_in is None:
                break
            batch = np.asarray(fill_in.next_round(coarse_positive, prior, filled, label[filled]))
        passed = np.sort(filled)
        stage = np.full(n, COARSE, object)
        stage[coarse_positive] = UNLABELLED
        stage[passed] = FINE
        requested = Counter()
        for group in GROUP_SPECS:
            asked = walked.asked.get(group, np.zeros(n, bool)).copy()
            asked[passed] = True
            if asked.any():
                requested[group] = int(asked.sum())
        rejected_by = np.where((label == 1) | (stage == UNLABELLED), "", stage).astype(object)
        quality = np.full(n, np.nan)
        quality[passed] = fine.quality(p_xgb[passed], p_svm[passed])
        return Decision(label, stage, rejected_by, p_xgb, p_svm, requested, quality)

    def prior(
        self, source: MetricSource, asked: dict[str, np.ndarray], indices: np.ndarray
    ) -> np.ndarray:
        """(len(indices),) the fine stage's joint score (``FineModel.predict_proba``) on what
        the coarse walk knows of ``indices``: the groups it ``asked`` for each, every other
        metric missing (XGBoost routes a missing value by its learnt default, the SVM's
        imputer fills it). No metric is computed: the source already holds those values."""
        partial = np.full((len(indices), len(METRIC_NAMES)), np.nan)
        column = {name: i for i, name in enumerate(METRIC_NAMES)}
        for group, seen in asked.items():
            rows = np.flatnonzero(seen[indices])
            if len(rows) == 0:
                continue
            for name, values in source.group_values(group, indices[rows]).items():
                partial[rows, column[name]] = values
        if len(indices) == 0:
            return np.zeros(0)
        return self.fine_.predict_proba(partial)[:, 1]

    def predict(self, X) -> np.ndarray:
        """(n,) 0/1 labels of full metric vectors (n, 36)."""
        return self.decide(X).label.astype(np.int64)

    def predict_proba(self, X) -> np.ndarray:
        """(n, 2): 0 for what the coarse tree rejects, else the fine model's joint score
        (``FineModel.predict_proba``); ``predict`` is the positive column at or above 0.5."""
        check_is_fitted(self, "tree_")
        X = np.asarray(X, np.float64)
        positive = np.zeros(len(X))
        passed = self.coarse(X)
        if passed.any():
            positive[passed] = self.fine_.predict_proba(X[passed])[:, 1]
        return np.column_stack([1.0 - positive, positive])

    @property
    def thresholds(self) -> dict[str, float]:
        """The fine models' acceptance thresholds, by model."""
        return {"xgb": self.fine_.xgb_threshold_, "svm": self.fine_.svm_threshold_}

    # -- persistence -----------------------------------------------------------------------

    def save(self, directory: str | Path, evaluator_id: str | None = None) -> Path:
        """Write the evaluator directory atomically (``staged``: a sibling, then a rename).

        ``directory`` must not exist, or be empty.
        """
        check_is_fitted(self, "tree_")
        directory = Path(directory)
        if directory.exists() and any(directory.iterdir()):
            raise FileExistsError(f"{directory} exists and is not empty")
        # 0755 whatever the umask: an evaluator is for everyone.
        with staged(directory, mode=0o755) as work:
            tree = self.tree_
            arrays = {k: tree.tree_[k] for k in TREE_ARRAYS}
            np.savez(
                work / TREE_FILE,
                leaf_class=tree.leaf_class_,
                classes=np.asarray(tree.classes_, np.int64),
                **arrays,
            )
            self.fine_.xgb_.save_model(work / XGB_FILE)
            import skops.io

            skops.io.dump(self.fine_.svm_, work / SVM_FILE)
            files = {name: sha256_file(work / name) for name in (TREE_FILE, XGB_FILE, SVM_FILE)}
            svm_types = skops_types(work / SVM_FILE)
            if not svm_types <= SVM_TYPES:
                raise EvaluatorError(
                    f"the SVM holds types the loader will refuse: {sorted(svm_types - SVM_TYPES)}"
                )
            manifest = {
                "format_version": FORMAT_VERSION,
                "evaluator_id": evaluator_id or directory.name,
                "metric_names": list(METRIC_NAMES),
                "feature_groups": FEATURE_GROUPS,
                "group_costs": dict(self.group_costs or {}),
                "tree_params": {
                    "omega": tree.omega,
                    "max_depth": tree.max_depth,
                    "min_samples_split": tree.min_samples_split,
                    "min_samples_leaf": tree.min_samples_leaf,
                },
                "thresholds": self.thresholds,
                **calibration_entry(self.fine_),
                "report": self.report_,
                "files": files,
                "svm_types": sorted(svm_types),
            }
            manifest["content_hash"] = content_hash(manifest)
            (work / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        self.evaluator_id_, self.content_hash_ = manifest["evaluator_id"], manifest["content_hash"]
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> Evaluator:
        """Read an evaluator directory, refusing anything its manifest does not vouch for."""
        directory = Path(directory)
        manifest = verified_manifest(directory)
        tree_params = manifest["tree_params"]
        report = manifest.get("report", {})
        evaluator = cls(
            group_costs=dict(manifest["group_costs"]),
            omega=tree_params["omega"],
            target_recall=report.get("target_recall", 0.99),
            target_precision=report.get("target_precision", 0.95),
            max_depth=tree_params["max_depth"],
            min_samples_leaf=tree_params["min_samples_leaf"],
        )
        with np.load(directory / TREE_FILE, allow_pickle=False) as arrays:
            tree = new_tree(manifest["group_costs"], **tree_params)
            tree.tree_ = {k: arrays[k] for k in TREE_ARRAYS}
            tree.leaf_class_ = arrays["leaf_class"]
            tree.classes_ = arrays["classes"]
        tree.feature_groups_ = list(FEATURE_GROUPS)
        tree.n_features_in_ = len(METRIC_NAMES)
        tree._costs = dict(manifest["group_costs"])
        positive = [c for c in tree._costs.values() if c > 0]
        tree.unit_cost_ = min(positive) if positive else 1.0

        from xgboost import XGBClassifier

        fine = FineModel(evaluator.target_precision)
        fine.xgb_ = XGBClassifier()
        fine.xgb_.load_model(directory / XGB_FILE)
        fine.svm_ = load_svm(directory / SVM_FILE, manifest.get("svm_types", []))
        fine.xgb_threshold_ = float(manifest["thresholds"]["xgb"])
        fine.svm_threshold_ = float(manifest["thresholds"]["svm"])
        if "calibration" in manifest:  # evaluators saved before issue 31 have none
            fine.calibration_ = tuple(
                np.asarray(manifest["calibration"][k], np.float64) for k in ("scores", "quality")
            )
            fine.operating_points_ = {k: float(v) for k, v in manifest["operating_points"].items()}
        fine.classes_ = np.array([0, 1])
        fine.n_features_in_ = len(METRIC_NAMES)
        evaluator.tree_, evaluator.fine_, evaluator.report_ = tree, fine, report
        evaluator.classes_ = np.array([0, 1])
        evaluator.n_features_in_ = len(METRIC_NAMES)
        evaluator.evaluator_id_ = manifest["evaluator_id"]
        evaluator.content_hash_ = manifest["content_hash"]
        return evaluator


def _reachable(nodes: dict[str, np.ndarray]) -> np.ndarray:
    seen, todo = [], [0]
    while todo:
        node = todo.pop()
        seen.append(node)
        if nodes["feature"][node] != LEAF:
            todo += [int(nodes["left"][node]), int(nodes["right"][node])]
    return np.array(sorted(seen))
