"""The per-object pipeline and the shard task that runs it for K objects.

load -> normalise -> sample -> contacts -> centre -> label (the evaluator's coarse tree
walks the grasps lazily, fill-in and the fine stage for what it passes) -> balance ->
render -> project -> rows. A failing object becomes a ``failed`` row with its reason; it
never fails the shard.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import traceback
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from gmd.evaluator.labelling import COARSE, FINE, balance, provisional_labels
from gmd.evaluator.lazy import walk
from gmd.evaluator.model import FEATURE_GROUPS, Evaluator, default_evaluator_path
from gmd.schema.conventions import project_grasps, wrap_angle
from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES
from gmd.schema.tables import GRASPS_SCHEMA, OBJECTS_SCHEMA
from gmd.schema.writer import new_temp_shard, write_shard_files
from gmd.workers.contacts import centre_on_contacts, compute_contacts
from gmd.workers.corpus import CorpusEntry
from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import LoadLimits, MeshRejected, load_mesh
from gmd.workers.metrics import MetricParams, MetricStore, ObjectContext
from gmd.workers.physics import TrialParams
from gmd.workers.preparation import PrepareParams, prepare_object
from gmd.workers.rendering import CameraParams, renderer_for, sample_cameras
from gmd.workers.sampling import Candidates, SamplingParams, sample_candidates
from gmd.workers.sandbox import SandboxLimits, run_sandboxed

PROVISIONAL = "provisional"
DEFAULT_EVALUATOR = "default"


@dataclass(frozen=True)
class JobParams:
    """Everything that determines a job's output; recorded in the dataset manifest."""

    gripper: GripperSpec = field(default_factory=GripperSpec)
    sampling: SamplingParams = field(default_factory=SamplingParams)
    prepare: PrepareParams = field(default_factory=PrepareParams)
    trial: TrialParams = field(default_factory=TrialParams)
    camera: CameraParams = field(default_factory=CameraParams)
    limits: LoadLimits = field(default_factory=LoadLimits)
    metrics: MetricParams = field(default_factory=MetricParams)
    seed: int = 0
    shard_size: int = 4
    # Groups computed for every candidate, every candidate kept (exhaustive / analysis
    # runs); empty means the labelling pipeline computes only what its labels need.
    groups: tuple[str, ...] = ()
    # "default" (the shipped evaluator), an evaluator directory, or "provisional" (force
    # closure and nominal success, no evaluator).
    evaluator: str = DEFAULT_EVALUATOR

    @property
    def exhaustive(self) -> bool:
        return bool(self.groups)

    def to_dict(self) -> dict[str, Any]:
        # JSON has no tuples: every tuple becomes a list, and from_dict turns them back.
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> JobParams:
        parts = {
            "gripper": GripperSpec,
            "sampling": SamplingParams,
            "prepare": PrepareParams,
            "trial": TrialParams,
            "camera": CameraParams,
            "limits": LoadLimits,
            "metrics": MetricParams,
        }

        def tuples(mapping: dict[str, Any]) -> dict[str, Any]:
            return {k: tuple(v) if isinstance(v, list) else v for k, v in mapping.items()}

        kwargs = tuples({k: v for k, v in values.items() if k not in parts})
        for name, kind in parts.items():
            if name in values:
                kwargs[name] = kind(**tuples(dict(values[name])))
        return cls(**kwargs)


@dataclass
class ObjectResult:
    row: dict[str, Any]
    depth: np.ndarray | None = None  # (5, h, w) float32
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    grasps: dict[str, np.ndarray] | None = None  # columns, rows of all images
    # Wall seconds per stage (STAGES), for `gmd bench pipeline`; not written to the shard.
    stage_seconds: Counter[str] = field(default_factory=Counter)
    group_candidates: Counter[str] = field(default_factory=Counter)  # computed per group


_EVALUATORS: dict[str, Evaluator] = {}


def evaluator_path(name: str) -> Path:
    return default_evaluator_path() if name == DEFAULT_EVALUATOR else Path(name)


def evaluator_for(name: str) -> Evaluator:
    """This process's copy of an evaluator, loaded (and verified) on first use."""
    if name not in _EVALUATORS:
        _EVALUATORS[name] = Evaluator.load(evaluator_path(name))
    return _EVALUATORS[name]


# The stages `stage_seconds` names; metric groups are named by their group (contacts, ...).
STAGES = ("prepare", "sample", "centre", "evaluator", "balance", "render", "project")


@contextmanager
def timed(seconds: Counter[str], stage: str) -> Iterator[None]:
    """Add the wall time of the block to ``seconds[stage]``."""
    started = time.perf_counter()
    try:
        yield
    finally:
        seconds[stage] += time.perf_counter() - started


def object_rng(seed: int, object_id: str) -> np.random.Generator:
    """A generator that depends only on the job seed and the object, not on sharding."""
    digest = hashlib.sha256(object_id.encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


def process_object(
    entry: CorpusEntry, params: JobParams, cache_dir: Path | None = None
) -> ObjectResult:
    """Run the whole pipeline for one object; failures come back as a failed row."""
    started, cpu_started = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {"object_id": entry.object_id, "source": entry.path, "status": "ok"}
    seconds: Counter[str] = Counter()
    try:
        result = _annotate(entry, params, cache_dir, row, seconds)
    except MeshRejected as error:
        row.update(status="failed", error=str(error))
        result = ObjectResult(row)
    except Exception as error:  # a bug or a native failure must not cost the shard
        last = traceback.extract_tb(error.__traceback__)[-1]
        row.update(
            status="failed",
            error=f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})",
        )
        result = ObjectResult(row)
    result.stage_seconds = seconds
    row["seconds"] = time.perf_counter() - started
    row["cpu_seconds"] = time.process_time() - cpu_started
    return result


@dataclass
class ObjectMetrics:
    """One prepared object's grasps and their metric store, before labelling."""

    prepared: Any
    sampled: Candidates
    candidates: Candidates
    sampled_id: np.ndarray
    store: MetricStore


def object_metrics(
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None,
    row: dict[str, Any],
    seconds: Counter[str] | None = None,
) -> ObjectMetrics:
    """Load, prepare, sample, compute contacts and centre: a store ready for any metric."""
    gripper = params.gripper
    seconds = Counter() if seconds is None else seconds
    with timed(seconds, "prepare"):
        prepared = _prepare(entry, params, cache_dir, row)
    with timed(seconds, "sample"):
        sampled = sample_candidates(prepared.mesh.bounds, gripper.max_opening, params.sampling)
    with timed(seconds, "contacts"):
        contacts = compute_contacts(prepared.mesh, sampled, gripper)
    with timed(seconds, "centre"):
        candidates, contacts, sampled_id = centre_on_contacts(
            prepared.mesh, sampled, contacts, gripper
        )
    context = _context(entry, params, prepared, candidates)
    return ObjectMetrics(prepared, sampled, candidates, sampled_id, MetricStore(context, contacts))


def load_and_prepare(path: str, params: JobParams, cache_dir: Path | None):
    """Load a corpus file and prepare its object: the content hash and the PreparedObject."""
    loaded = load_mesh(path, params.limits)
    return loaded.content_hash, prepare_object(loaded, params.gripper, params.prepare, cache_dir)


def _prepare(entry: CorpusEntry, params: JobParams, cache_dir: Path | None, row: dict[str, Any]):
    # Parsing and the native preparation steps see the stranger's file: in a sandbox.
    limits = SandboxLimits(params.limits.sandbox_seconds, params.limits.sandbox_memory_bytes)
    row["content_hash"], prepared = run_sandboxed(
        load_and_prepare,
        entry.path,
        params,
        cache_dir,
        step="loading and preparing the mesh",
        limits=limits,
    )
    row.update(scale=prepared.scale, pose=prepared.pose.ravel().tolist(), mass=prepared.mass)
    return prepared


def _context(entry: CorpusEntry, params: JobParams, prepared, candidates) -> ObjectContext:
    return ObjectContext(
        mesh=prepared.mesh,
        candidates=candidates,
        center_of_mass=prepared.com,
        mass=prepared.mass,
        collision_path=prepared.collision_path,
        body_pose=prepared.body_pose,
        gripper=params.gripper,
        metric_params=params.metrics,
        trial_params=params.trial,
        seed=params.seed,
        object_id=entry.object_id,
    )


def grasps_metrics(
    entry: CorpusEntry, params: JobParams, centers: np.ndarray, phis: np.ndarray
) -> MetricStore:
    """A metric store for given grasps of one object (prepared as a job would prepare it).

    Parameters
    ----------
    centers : (n, 3) float64, metres, in the prepared object's world frame
    phis : (n,) float64, radians
    """
    prepared = _prepare(entry, params, None, {})
    grasps = Candidates(np.asarray(centers, np.float64), np.asarray(phis, np.float64))
    return MetricStore(_context(entry, params, prepared, grasps))


def label_grasps(store: MetricStore, params: JobParams) -> dict[str, np.ndarray]:
    """Label every candidate of an object: the evaluator, lazily, or the provisional rule.

    Groups in ``params.groups`` are computed for every candidate first; the evaluator's
    lazy walk and fill-in then compute only what is still missing, so the labels are the
    ones a plain job gives.

    Returns
    -------
    columns : dict with ``label`` (n,) int8, ``stage`` (n,) object, ``rejected_by`` (n,)
        object ("coarse"/"fine" for negatives), ``p_xgb`` and ``p_svm`` (n,) float64
    """
    n = len(store)
    evaluator = None if params.evaluator == PROVISIONAL else evaluator_for(params.evaluator)
    complete = params.exhaustive and set(params.groups) == set(GROUP_SPECS)
    if params.exhaustive:
        store.compute_all(params.groups)
    if evaluator is None:
        if not params.exhaustive:
            # Only candidates in force closure can pass the provisional rule.
            store.compute("trial", np.flatnonzero(store.values["force_closure"] == 1))
        labels, rejected_by = provisional_labels(store.values)
        nan = np.full(n, np.nan)
        return {
            "label": labels,
            "stage": np.full(n, PROVISIONAL, object),
            "rejected_by": rejected_by,
            "p_xgb": nan,
            "p_svm": nan.copy(),
        }
    if complete:
        decided = evaluator.decide(store.matrix())
    else:
        coarse = walk(evaluator.tree, list(METRIC_NAMES), FEATURE_GROUPS, n, store.group_values)
        positive = np.flatnonzero(coarse.label == 1)
        # Supplementary fill-in: coarse positives get all 36 metrics for the fine stage.
        store.compute_all(GROUP_SPECS, positive)
        p_xgb, p_svm = np.full(n, np.nan), np.full(n, np.nan)
        p_xgb[positive], p_svm[positive] = evaluator.fine.probabilities(store.matrix(positive))
        label = np.zeros(n, np.int8)
        label[positive] = evaluator.fine.accept(p_xgb[positive], p_svm[positive])
        stage = np.full(n, COARSE, object)
        stage[positive] = FINE
        decided = {"label": label, "stage": stage, "p_xgb": p_xgb, "p_svm": p_svm}
    decided["rejected_by"] = np.where(decided["label"] == 1, "", decided["stage"]).astype(object)
    return decided


def _annotate(
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None,
    row: dict[str, Any],
    seconds: Counter[str],
) -> ObjectResult:
    rng = object_rng(params.seed, entry.object_id)
    found = object_metrics(entry, params, cache_dir, row, seconds)
    prepared, candidates, sampled_id, store = (
        found.prepared,
        found.candidates,
        found.sampled_id,
        found.store,
    )
    groups_before = sum(store.seconds.values())
    with timed(seconds, "evaluator"):
        decided = label_grasps(store, params)
    # The evaluator's own time: what labelling took beyond the metric groups it asked for.
    seconds["evaluator"] -= sum(store.seconds.values()) - groups_before
    seconds.update(store.seconds)
    labels = decided["label"]
    computed = Counter(store.computed)
    computed["contacts"] = len(found.sampled)  # before centring, outside the store
    with timed(seconds, "balance"):
        if params.exhaustive:
            keep = np.arange(len(candidates))
        else:
            keep = balance(labels, decided["rejected_by"], rng)
    metrics = store.values
    row.update(
        n_candidates=len(found.sampled),
        n_unique=len(candidates),
        n_positive=int(labels[keep].sum()),
        n_negative=int(len(keep) - labels[keep].sum()),
        n_trials=store.computed["trial"]
        + store.computed["shake"]
        + params.metrics.robust_trials * store.computed["robust_trials"],
    )

    with timed(seconds, "render"):
        intrinsics, extrinsics = sample_cameras(
            prepared.mesh.bounds.mean(axis=0), rng, params.camera
        )
        renderer = renderer_for(params.camera.width, params.camera.height)
        depth = renderer.render(prepared.mesh, intrinsics, extrinsics, params.camera.table_size)
    with timed(seconds, "project"):
        grasps = _image_rows(
            params, candidates, sampled_id, keep, decided, metrics, intrinsics, extrinsics
        )
    return ObjectResult(
        row, depth, intrinsics, extrinsics, grasps, stage_seconds=seconds, group_candidates=computed
    )


def _image_rows(
    params: JobParams,
    candidates: Candidates,
    sampled_id: np.ndarray,
    keep: np.ndarray,
    decided: dict[str, np.ndarray],
    metrics: dict[str, np.ndarray],
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
) -> dict[str, np.ndarray]:
    """grasps.parquet columns of the kept grasps, projected into every image."""
    gripper = params.gripper
    labels = decided["label"]

    centers, phis = candidates.centers[keep], candidates.phis[keep]
    widths = np.where(
        metrics["contact_found"][keep] == 1, metrics["grasp_width"][keep], gripper.max_opening
    )
    columns: dict[str, list[np.ndarray]] = {}
    for image in range(len(extrinsics)):
        projected = project_grasps(
            centers, phis, widths, gripper.finger_width, intrinsics[image], extrinsics[image]
        )
        per_image = {
            "image_id": np.full(len(keep), image, np.int32),
            "candidate_id": sampled_id[keep],
            **{k: projected[k] for k in ("u", "v", "angle", "width_px", "jaw_px")},
            "x": centers[:, 0],
            "y": centers[:, 1],
            "z": centers[:, 2],
            "phi": wrap_angle(phis),
            "width": widths,
            "label": labels[keep],
            "stage": decided["stage"][keep],
            "p_xgb": decided["p_xgb"][keep],
            "p_svm": decided["p_svm"][keep],
            **{name: metrics[name][keep] for name in METRIC_NAMES},
        }
        for key, values in per_image.items():
            columns.setdefault(key, []).append(values)
    return {key: np.concatenate(parts) for key, parts in columns.items()}


def process_shard(
    shard_id: str,
    entries: list[CorpusEntry],
    params: JobParams,
    dataset_root: str,
    cache_dir: str | None = None,
) -> dict[str, Any]:
    """Annotate K objects and write them as one uncommitted shard.

    Returns
    -------
    summary : dict with ``shard_id``, ``temp_dir`` (to commit) and ``counts``
    """
    results = [process_object(e, params, Path(cache_dir) if cache_dir else None) for e in entries]
    temp_dir, counts = write_results(shard_id, results, params, dataset_root)
    return {
        "shard_id": shard_id,
        "temp_dir": str(temp_dir),
        "counts": counts,
        "objects": [
            {
                "object_id": r.row["object_id"],
                "status": r.row["status"],
                "error": r.row.get("error"),
                "seconds": r.row["seconds"],
            }
            for r in results
        ],
    }


def write_results(
    shard_id: str, results: list[ObjectResult], params: JobParams, dataset_root: str
) -> tuple[Path, dict[str, int]]:
    """Write annotated objects as one uncommitted shard: its temporary folder and counts."""
    depth, intrinsics, extrinsics, object_index, grasp_parts = [], [], [], [], []
    image_offset = 0
    for index, result in enumerate(results):
        if result.depth is None:
            continue
        n_images = len(result.depth)
        depth.append(result.depth)
        intrinsics.append(result.intrinsics)
        extrinsics.append(result.extrinsics)
        object_index.append(np.full(n_images, index, np.int32))
        grasps = dict(result.grasps)
        grasps["image_id"] = grasps["image_id"] + image_offset
        grasps["object_id"] = np.full(len(grasps["image_id"]), result.row["object_id"], object)
        grasp_parts.append(grasps)
        image_offset += n_images
    height, width = params.camera.height, params.camera.width
    grasp_table = _grasp_table(grasp_parts)
    object_table = pa.Table.from_pylist(
        [{name: r.row.get(name) for name in OBJECTS_SCHEMA.names} for r in results],
        schema=OBJECTS_SCHEMA,
    )
    temp_dir = new_temp_shard(dataset_root, shard_id)
    write_shard_files(
        temp_dir,
        np.concatenate(depth) if depth else np.zeros((0, height, width), np.float32),
        np.concatenate(intrinsics) if intrinsics else np.zeros((0, 3, 3)),
        np.concatenate(extrinsics) if extrinsics else np.zeros((0, 4, 4)),
        np.concatenate(object_index) if object_index else np.zeros(0, np.int32),
        grasp_table,
        object_table,
    )
    labels = grasp_table.column("label").to_numpy()
    counts = {
        "objects": len(results),
        "failed": sum(r.row["status"] == "failed" for r in results),
        "images": image_offset,
        "grasps": len(labels),
        "positives": int(labels.sum()),
        "trials": sum(r.row.get("n_trials") or 0 for r in results),
        "candidates": sum(r.row.get("n_candidates") or 0 for r in results),
    }
    return temp_dir, counts


def _grasp_table(parts: list[dict[str, np.ndarray]]) -> pa.Table:
    if not parts:
        return GRASPS_SCHEMA.empty_table()
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    arrays = []
    for schema_field in GRASPS_SCHEMA:
        name = schema_field.name
        if name == "stage":
            values = pa.array(merged[name].astype(str)).dictionary_encode().cast(schema_field.type)
        elif name in METRIC_NAMES or name in ("p_xgb", "p_svm"):
            # NaN means "not computed" in memory; on disk it is a null, as the format says.
            column = merged[name]
            values = pa.array(column, schema_field.type, mask=np.isnan(column))
        else:
            values = pa.array(merged[name]).cast(schema_field.type)
        arrays.append(values)
    return pa.Table.from_arrays(arrays, schema=GRASPS_SCHEMA)
