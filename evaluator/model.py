"""The two-stage evaluator, and its directory on disk in safe formats only.

An evaluator directory holds ``manifest.json`` (version, metric list, group costs,
thresholds, training report, the sha256 of every file and a content hash over them),
``coarse_tree.npz`` (plain arrays, read with ``allow_pickle=False``), ``fine_xgb.json``
(XGBoost's own JSON) and ``fine_svm.skops`` (skops, which rebuilds only the scikit-learn
and numpy types it is allowed to). Loading checks every hash, refuses any file the manifest
does not list, and never unpickles.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gmd.evaluator.fine import FineModel
from gmd.evaluator.tree import CostSensitiveTreeClassifier
from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES, METRIC_TO_GROUP
from gmd.schema.writer import sha256_file

FORMAT_VERSION = 1
TREE_FILE, XGB_FILE, SVM_FILE, MANIFEST = (
    "coarse_tree.npz",
    "fine_xgb.json",
    "fine_svm.skops",
    "manifest.json",
)
TREE_ARRAYS = ("feature", "threshold", "left", "right", "nan_left", "counts", "path_cost")
# Types the SVM pipeline is made of; skops refuses to build anything else.
SVM_TYPE_PREFIXES = ("sklearn.", "numpy.", "builtins.", "scipy.")

FEATURE_GROUPS = [METRIC_TO_GROUP[name] for name in METRIC_NAMES]
GROUP_REQUIRES = {name: spec.requires for name, spec in GROUP_SPECS.items()}
# The shake group runs the nominal trial on the way (gmd.workers.metrics).
GROUP_YIELDS = {"shake": ("trial",)}


class EvaluatorError(ValueError):
    """An evaluator directory that cannot be trusted or read."""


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


@dataclass
class Evaluator:
    """Coarse cost-sensitive tree, then XGBoost and SVM that must both accept.

    Attributes
    ----------
    tree : CostSensitiveTreeClassifier, fitted and pruned for recall; class 1 = positive
    fine : FineModel
    group_costs : dict group -> seconds per candidate the tree was trained with
    report : dict, the training report
    """

    tree: CostSensitiveTreeClassifier
    fine: FineModel
    group_costs: dict[str, float]
    report: dict[str, Any] = field(default_factory=dict)
    evaluator_id: str = "unsaved"
    content_hash: str = ""

    def coarse(self, X: np.ndarray) -> np.ndarray:
        """(n,) bool, the coarse stage's verdict on full metric vectors (n, 36)."""
        return self.tree.predict(X) == 1

    def decide(self, X: np.ndarray) -> dict[str, np.ndarray]:
        """Both stages on full metric vectors: label, stage and the fine probabilities."""
        coarse = self.coarse(X)
        p_xgb = np.full(len(X), np.nan)
        p_svm = np.full(len(X), np.nan)
        rows = np.flatnonzero(coarse)
        p_xgb[rows], p_svm[rows] = self.fine.probabilities(X[rows])
        accepted = np.zeros(len(X), bool)
        accepted[rows] = self.fine.accept(p_xgb[rows], p_svm[rows])
        return {
            "label": accepted.astype(np.int8),
            "stage": np.where(coarse, "fine", "coarse").astype(object),
            "p_xgb": p_xgb,
            "p_svm": p_svm,
        }

    # -- persistence -----------------------------------------------------------------------

    def save(self, directory: str | Path, evaluator_id: str | None = None) -> Path:
        """Write the evaluator directory atomically (a temporary sibling, then a rename)."""
        directory = Path(directory)
        if directory.exists() and any(directory.iterdir()):
            raise FileExistsError(f"{directory} exists and is not empty")
        directory.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}-"))
        try:
            tree = self.tree
            arrays = {k: tree.tree_[k] for k in TREE_ARRAYS}
            np.savez(
                work / TREE_FILE,
                leaf_class=tree.leaf_class_,
                classes=np.asarray(tree.classes_, np.int64),
                **arrays,
            )
            self.fine.xgb.save_model(work / XGB_FILE)
            import skops.io

            skops.io.dump(self.fine.svm, work / SVM_FILE)
            files = {name: sha256_file(work / name) for name in (TREE_FILE, XGB_FILE, SVM_FILE)}
            manifest = {
                "format_version": FORMAT_VERSION,
                "evaluator_id": evaluator_id or directory.name,
                "metric_names": list(METRIC_NAMES),
                "feature_groups": FEATURE_GROUPS,
                "group_costs": self.group_costs,
                "tree_params": {
                    "omega": tree.omega,
                    "max_depth": tree.max_depth,
                    "min_samples_split": tree.min_samples_split,
                    "min_samples_leaf": tree.min_samples_leaf,
                },
                "thresholds": {
                    "xgb": self.fine.xgb_threshold,
                    "svm": self.fine.svm_threshold,
                },
                "report": self.report,
                "files": files,
            }
            manifest["content_hash"] = _content_hash(manifest)
            (work / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
            if directory.exists():
                directory.rmdir()
            work.chmod(0o755)  # mkdtemp makes it private; an evaluator is for everyone
            os.replace(work, directory)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
        self.evaluator_id, self.content_hash = manifest["evaluator_id"], manifest["content_hash"]
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> Evaluator:
        """Read an evaluator directory, refusing anything its manifest does not vouch for."""
        directory = Path(directory)
        manifest_path = directory / MANIFEST
        if not manifest_path.is_file():
            raise EvaluatorError(f"{directory} is not an evaluator directory (no {MANIFEST})")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise EvaluatorError(f"{manifest_path} is not valid JSON: {error}") from error
        if manifest.get("format_version") != FORMAT_VERSION:
            raise EvaluatorError(
                f"{directory}: format version {manifest.get('format_version')!r}, "
                f"this release reads {FORMAT_VERSION}"
            )
        files = manifest.get("files", {})
        extra = sorted(p.name for p in directory.iterdir() if p.name not in {*files, MANIFEST})
        if extra:
            raise EvaluatorError(f"{directory} holds files its manifest does not list: {extra}")
        for name in (TREE_FILE, XGB_FILE, SVM_FILE):
            if name not in files:
                raise EvaluatorError(f"{directory}: the manifest lists no {name}")
            if sha256_file(directory / name) != files[name]:
                raise EvaluatorError(f"{directory}/{name} does not match its manifest hash")
        if _content_hash(manifest) != manifest.get("content_hash"):
            raise EvaluatorError(f"{directory}: the manifest's content hash does not match")
        if manifest.get("metric_names") != list(METRIC_NAMES):
            raise EvaluatorError(f"{directory} was trained on another metric list")

        with np.load(directory / TREE_FILE, allow_pickle=False) as arrays:
            tree = new_tree(manifest["group_costs"], **manifest["tree_params"])
            tree.tree_ = {k: arrays[k] for k in TREE_ARRAYS}
            tree.leaf_class_ = arrays["leaf_class"]
            tree.classes_ = arrays["classes"]
        tree.feature_groups_ = list(FEATURE_GROUPS)
        tree.n_features_in_ = len(METRIC_NAMES)
        tree._costs = dict(manifest["group_costs"])
        positive = [c for c in tree._costs.values() if c > 0]
        tree.unit_cost_ = min(positive) if positive else 1.0

        from xgboost import XGBClassifier

        xgb = XGBClassifier()
        xgb.load_model(directory / XGB_FILE)
        svm = _load_svm(directory / SVM_FILE)
        thresholds = manifest["thresholds"]
        fine = FineModel(xgb, svm, float(thresholds["xgb"]), float(thresholds["svm"]))
        return cls(
            tree,
            fine,
            dict(manifest["group_costs"]),
            manifest.get("report", {}),
            manifest["evaluator_id"],
            manifest["content_hash"],
        )


def _load_svm(path: Path):
    import skops.io

    untrusted = skops.io.get_untrusted_types(file=path)
    refused = [t for t in untrusted if not t.startswith(SVM_TYPE_PREFIXES)]
    if refused:
        raise EvaluatorError(f"{path} would build types outside scikit-learn: {refused}")
    return skops.io.load(path, trusted=untrusted)


def _content_hash(manifest: dict[str, Any]) -> str:
    body = {k: v for k, v in manifest.items() if k != "content_hash"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def default_evaluator_path() -> Path:
    """The evaluator shipped with the project, trained on the reference set."""
    return Path(__file__).with_name("default")
