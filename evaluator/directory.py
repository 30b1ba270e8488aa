"""An evaluator's directory: its files, its manifest and the checks that make loading it safe.

Loading refuses a directory with any file the manifest does not list, a file whose sha256
differs, a manifest whose content hash differs, and a skops file that would build types
outside the fine model's pipeline; nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gmd.schema.files import sha256_file
from gmd.schema.metrics import METRIC_NAMES

if TYPE_CHECKING:
    from gmd.evaluator.fine import FineModel

FORMAT_VERSION = 2  # 2: svm_types, the exact types of the SVM file
TREE_FILE, XGB_FILE, SVM_FILE, MANIFEST = (
    "coarse_tree.npz",
    "fine_xgb.json",
    "fine_svm.skops",
    "manifest.json",
)
TREE_ARRAYS = ("feature", "threshold", "left", "right", "nan_left", "counts", "path_cost")
# Every type the fine model's SVM pipeline is made of (fine._svm: imputer with its missing
# indicator, scaler, calibrated SVC), by exact name; tests/test_evaluator.py checks that a
# freshly trained pipeline holds no other. Nothing is trusted by prefix.
SVM_TYPES = frozenset(
    (
        "builtins.dict",
        "builtins.list",
        "builtins.str",
        "builtins.tuple",
        "numpy.dtype",
        "numpy.float64",
        "numpy.ndarray",
        "sklearn.calibration.CalibratedClassifierCV",
        "sklearn.calibration._CalibratedClassifier",
        "sklearn.calibration._SigmoidCalibration",
        "sklearn.impute._base.MissingIndicator",
        "sklearn.impute._base.SimpleImputer",
        "sklearn.pipeline.Pipeline",
        "sklearn.preprocessing._data.StandardScaler",
        "sklearn.svm._classes.SVC",
    )
)


class EvaluatorError(ValueError):
    """An evaluator directory that cannot be trusted or read."""


def calibration_entry(fine: FineModel) -> dict[str, Any]:
    """The manifest's ``calibration`` (the isotonic map's points) and ``operating_points``,
    where the fine model has them."""
    if getattr(fine, "calibration_", None) is None:
        return {}
    scores, quality = fine.calibration_
    return {
        "calibration": {"scores": scores.tolist(), "quality": quality.tolist()},
        "operating_points": dict(fine.operating_points_),
    }


def verified_manifest(directory: Path) -> dict[str, Any]:
    """The manifest of an evaluator directory whose every file matches it."""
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
    if content_hash(manifest) != manifest.get("content_hash"):
        raise EvaluatorError(f"{directory}: the manifest's content hash does not match")
    if manifest.get("metric_names") != list(METRIC_NAMES):
        raise EvaluatorError(f"{directory} was trained on another metric list")
    return manifest


def skops_types(path: Path) -> frozenset[str]:
    """Every type a skops file would build, by full name (``module.Class``), read from its
    schema without building anything."""
    try:
        with zipfile.ZipFile(path) as archive:
            schema = json.loads(archive.read("schema.json"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as error:
        raise EvaluatorError(f"{path} is not a skops file: {error}") from error
    found: set[str] = set()
    todo = [schema]
    while todo:
        node = todo.pop()
        if isinstance(node, dict):
            if isinstance(node.get("__module__"), str) and isinstance(node.get("__class__"), str):
                found.add(f"{node['__module__']}.{node['__class__']}")
            todo.extend(node.values())
        elif isinstance(node, list):
            todo.extend(node)
    return frozenset(found)


def load_svm(path: Path, recorded: list[str]):
    """The SVM pipeline, if its file holds exactly the types recorded at training and those
    are all types of the fine model's pipeline."""
    import skops.io

    held = skops_types(path)
    outside = sorted(held - SVM_TYPES)
    if outside:
        raise EvaluatorError(f"{path} would build types the fine model never has: {outside}")
    if held != set(recorded):
        raise EvaluatorError(f"{path} holds other types than its manifest records")
    untrusted = skops.io.get_untrusted_types(file=path)
    if not set(untrusted) <= SVM_TYPES:  # skops' own reading of the file must agree
        raise EvaluatorError(f"{path} would build types the fine model never has: {untrusted}")
    return skops.io.load(path, trusted=sorted(set(untrusted) & SVM_TYPES))


def content_hash(manifest: dict[str, Any]) -> str:
    body = {k: v for k, v in manifest.items() if k != "content_hash"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def default_evaluator_path() -> Path:
    """The evaluator shipped with the project, trained on the reference set."""
    return Path(__file__).with_name("default")
