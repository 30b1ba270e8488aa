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
import re
import signal
import threading
import time
import traceback
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from gmd.evaluator.decision import (
    DEFAULT_FILL_IN_BUDGET,
    FINE,
    PROVISIONAL,
    UNLABELLED,
    Decision,
)
from gmd.evaluator.model import Evaluator, default_evaluator_path
from gmd.evaluator.provisional import ProvisionalRule
from gmd.schema.conventions import project_grasps, wrap_angle
from gmd.schema.files import redact_paths
from gmd.schema.metrics import METRIC_NAMES
from gmd.schema.tables import GRASPS_SCHEMA, grasp_table, object_table
from gmd.schema.writer import ShardWriter, new_temp_shard
from gmd.workers.balance import balance
from gmd.workers.contacts import centre_on_contacts, compute_contacts
from gmd.workers.corpus import CorpusEntry
from gmd.workers.gripper import PRESETS, GripperSpec
from gmd.workers.meshes import LoadLimits, MeshRejected, load_mesh
from gmd.workers.metrics import MetricParams, MetricStore, ObjectContext
from gmd.workers.physics import INVALID_REASONS, TrialParams, discard_worlds, world_for
from gmd.workers.preparation import PrepareParams, prepare_object
from gmd.workers.rendering import CameraParams, renderer_for, sample_cameras
from gmd.workers.sampling import Candidates, SamplingParams, diverse_subset, sample_candidates
from gmd.workers.sandbox import SandboxLimits, run_sandboxed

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
    # Distinct grasps per object the evaluator's fill-in labels fully (every metric, the
    # fine stage), spread evenly over the coarse positives (Poisson-disk sampling); the other
    # coarse positives stay unlabelled and are not kept. 0: every coarse positive.
    fill_in_budget: int = DEFAULT_FILL_IN_BUDGET
    # Noisy trials one draw at a time, stopped once they cannot change a grasp's label.
    sequential_trials: bool = True

    def __post_init__(self) -> None:
        if self.fill_in_budget < 0:
            raise ValueError("fill_in_budget is a count of grasps (0 for no budget)")

    @property
    def exhaustive(self) -> bool:
        return bool(self.groups)

    def to_dict(self) -> dict[str, Any]:
        """The parameters as JSON values (tuples become lists), for manifests and tasks."""
        return _JOB_PARAMS.dump_python(self, mode="json")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> JobParams:
        """Parameters from ``to_dict``'s output, validated.

        Raises
        ------
        ValueError
            naming each invalid parameter and why, in one line.
        """
        try:
            return _JOB_PARAMS.validate_python(values)
        except ValidationError as error:
            problems = "; ".join(
                f"{'.'.join(map(str, e['loc']))}: {e['msg'].removeprefix('Value error, ')}"
                for e in error.errors()
            )
            raise ValueError(f"invalid job parameters: {problems}") from None

    @classmethod
    def from_options(
        cls,
        gripper: str = "default",
        grid_step: float = SamplingParams.grid_step,
        angles: int = SamplingParams.n_angles,
        views: int = CameraParams.n_views,
        image_size: int = CameraParams.width,
        target_size: float = PrepareParams.target_size,
        seed: int = 0,
        shard_size: int = 4,
        groups: tuple[str, ...] = (),
        evaluator: str = DEFAULT_EVALUATOR,
        fill_in_budget: int = DEFAULT_FILL_IN_BUDGET,
    ) -> JobParams:
        """A job from the options a person sets (``gmd run``, ``gmd submit``, ``POST /v1/jobs``).

        Raises
        ------
        ValueError
            for an unknown gripper preset or an invalid density.
        """
        if gripper not in PRESETS:
            raise ValueError(f"unknown gripper {gripper!r}; one of {', '.join(PRESETS)}")
        return cls(
            gripper=PRESETS[gripper],
            sampling=SamplingParams(grid_step=grid_step, n_angles=angles),
            prepare=PrepareParams(target_size=target_size),
            camera=dataclasses.replace(
                CameraParams(), n_views=views, width=image_size, height=image_size
            ),
            seed=seed,
            shard_size=shard_size,
            groups=tuple(groups),
            evaluator=evaluator,
            fill_in_budget=fill_in_budget,
        )


_JOB_PARAMS = TypeAdapter(JobParams)


@dataclass
class ObjectResult:
    row: dict[str, Any]
    depth: np.ndarray | None = None  # (5, h, w) float32
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    grasps: dict[str, np.ndarray] | None = None  # columns, rows of all images
    # Wall seconds per stage (TIMED_STAGES and groups), for `gmd bench pipeline`; not written.
    stage_seconds: Counter[str] = field(default_factory=Counter)
    group_candidates: Counter[str] = field(default_factory=Counter)  # computed per group


# What a registered evaluator may be called: a name, never a path.
EVALUATOR_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def evaluator_path(name: str, registry: Path | None = None) -> Path:
    """The directory of the evaluator a job names.

    "default" is the shipped evaluator; with a ``registry`` (a server's
    ``<data root>/evaluators``) a plain name is an evaluator the operator registered there
    (``gmd evaluator install``); anything else is a directory, for a person's own runs.
    """
    if name == DEFAULT_EVALUATOR:
        return default_evaluator_path()
    if registry is not None and EVALUATOR_NAME.fullmatch(name):
        return Path(registry) / name
    return Path(name)


@cache
def evaluator_for(name: str, registry: Path | None = None) -> Evaluator | ProvisionalRule:
    """This process's copy of the evaluator a job names, loaded (and verified) on first use;
    the provisional rule for "provisional"."""
    if name == PROVISIONAL:
        return ProvisionalRule()
    return Evaluator.load(evaluator_path(name, registry))


class ObjectTimeout(Exception):
    """An object took longer than its job's per-object limit."""


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise ``ObjectTimeout`` in this process if the block runs longer than ``seconds``.

    A signal timer of the worker itself, outside the sandbox, so it stops any stage (the
    sandboxed preparation is killed with it). Only the main thread gets signals: elsewhere
    (the API's worker threads) the block runs unlimited.
    """
    if not seconds or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise ObjectTimeout(f"took longer than {seconds:g} s, the job's limit per object")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# The stages `ObjectResult.stage_seconds` times besides the metric groups (contacts, ...).
TIMED_STAGES = ("prepare", "sample", "centre", "evaluator", "balance", "render", "project")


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
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None = None,
    evaluators: Path | None = None,
    evaluator: Evaluator | None = None,
) -> ObjectResult:
    """Run the whole pipeline for one object; failures come back as a failed row.

    ``evaluator`` is the job's evaluator, already loaded; without it the one
    ``params.evaluator`` names is loaded here (once per process), looked up in the registry
    ``evaluators`` (see ``evaluator_path``). The object fails, with its reason, after
    ``params.limits.object_seconds``.
    """
    started, cpu_started = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {
        "object_id": entry.object_id,
        "source": entry.recorded_source,
        "status": "ok",
    }
    seconds: Counter[str] = Counter()
    try:
        with time_limit(params.limits.object_seconds):
            result = _annotate(entry, params, cache_dir, evaluators, evaluator, row, seconds)
    except ObjectTimeout as error:
        discard_worlds()
        row.update(status="failed", error=str(error))
        result = ObjectResult(row)
    except MeshRejected as error:
        row.update(status="failed", error=str(error))
        result = ObjectResult(row)
    except Exception as error:  # a bug or a native failure must not cost the shard
        discard_worlds()
        last = traceback.extract_tb(error.__traceback__)[-1]
        row.update(
            status="failed",
            error=f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})",
        )
        result = ObjectResult(row)
    result.stage_seconds = seconds
    # The reason is read by whoever reads the dataset: file names, no paths of this machine.
    row["error"] = redact_paths(row.get("error"))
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
        sampled = sample_candidates(prepared.mesh.bounds, gripper, params.sampling)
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


def label_grasps(
    store: MetricStore,
    params: JobParams,
    evaluators: Path | None = None,
    evaluator: Evaluator | None = None,
) -> Decision:
    """Label every candidate of an object: the evaluator decides, lazily, over the store.

    Groups in ``params.groups`` are computed for every candidate first; the evaluator's
    lazy walk and fill-in then compute only what is still missing, so the labels are the
    ones a plain job gives. The fill-in covers at most ``params.fill_in_budget`` coarse
    positives (exhaustive runs: all), chosen by ``fill_in_choice`` with a generator of the
    object's own (so the choice does not depend on sharding or on other draws). The
    provisional rule, in an exhaustive run, labels by what was computed and asks for
    nothing more. ``evaluator``, when given, is the loaded evaluator ``params.evaluator``
    names (see ``process_object``).
    """
    decider = evaluator if evaluator is not None else evaluator_for(params.evaluator, evaluators)
    if isinstance(decider, ProvisionalRule):
        decider = ProvisionalRule(params.gripper.friction)
    if params.exhaustive:
        store.compute_all(params.groups)
        if isinstance(decider, ProvisionalRule):
            return decider.decide(store.known())
    if isinstance(decider, ProvisionalRule):
        return decider.decide(store)
    fill_in = None
    if params.fill_in_budget and not params.exhaustive:
        rng = object_rng(params.seed, f"{store.context.object_id}\0fill-in")
        fill_in = fill_in_choice(store.context.candidates, params, rng)
    return decider.decide(store, fill_in=fill_in, sequential=params.sequential_trials)


def fill_in_choice(candidates: Candidates, params: JobParams, rng: np.random.Generator):
    """The fill-in's choice among an object's coarse positives: ``params.fill_in_budget`` of
    them, spread evenly over position and angle (``diverse_subset``, with the half
    opening as the angle's lever: the distance a finger tip moves)."""

    def choose(passed: np.ndarray) -> np.ndarray:
        chosen = diverse_subset(
            candidates.centers[passed],
            candidates.phis[passed],
            params.fill_in_budget,
            params.gripper.max_opening / 2,
            rng,
        )
        return passed[chosen]

    return choose


def _annotate(
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None,
    evaluators: Path | None,
    evaluator: Evaluator | None,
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
    world = world_for(params.gripper)
    world.trial_counts.clear()
    with timed(seconds, "evaluator"):
        decided = label_grasps(store, params, evaluators, evaluator)
    trials = Counter(world.trial_counts)
    # The evaluator's own time: what labelling took beyond the metric groups it asked for.
    seconds["evaluator"] -= sum(store.seconds.values()) - groups_before
    seconds.update(store.seconds)
    labels = decided.label
    computed = Counter(store.computed)
    computed["contacts"] = len(found.sampled)  # before centring, outside the store
    with timed(seconds, "balance"):
        if params.exhaustive:
            keep = np.arange(len(candidates))
        else:
            keep = balance(labels, decided.rejected_by, rng)
    metrics = store.values
    row.update(
        n_candidates=len(found.sampled),
        n_unique=len(candidates),
        n_positive=int(labels[keep].sum()),
        n_negative=int(len(keep) - labels[keep].sum()),
        n_filled_in=int(np.sum(decided.stage == FINE)),
        n_unlabelled=int(np.sum(decided.stage == UNLABELLED)),
        n_trials=trials["trials"],
        n_invalid_trials=sum(trials[reason] for reason in INVALID_REASONS),
        invalid_reasons=json.dumps({r: trials[r] for r in INVALID_REASONS if trials[r]}),
        # Positives whose stored width is the trial's, not the predicted contacts' (> 5 mm).
        n_width_corrected=int(
            np.sum(
                (labels[keep] == 1)
                & (np.abs(metrics["grasp_width"][keep] - metrics["final_width"][keep]) > 0.005)
            )
        ),
    )

    with timed(seconds, "render"):
        intrinsics, extrinsics = sample_cameras(
            prepared.mesh.bounds.mean(axis=0), rng, params.camera
        )
        renderer = renderer_for(params.camera.width, params.camera.height)
        depth = renderer.render(prepared.mesh, intrinsics, extrinsics, params.camera.table_size)
    with timed(seconds, "project"):
        grasps = _image_rows(
            params, candidates, sampled_id, keep, decided, store, intrinsics, extrinsics
        )
    return ObjectResult(
        row, depth, intrinsics, extrinsics, grasps, stage_seconds=seconds, group_candidates=computed
    )


def stored_widths(metrics: dict[str, np.ndarray], gripper) -> np.ndarray:
    """The opening written for each grasp: where the nominal trial held the object, the jaw
    opening it held it at (``final_width``); otherwise the predicted contacts' width, and
    the full opening without contacts. A positive whose jaws stopped elsewhere than the
    predicted contacts (the trial found other surfaces) so gets the width it really has."""
    predicted = np.where(metrics["contact_found"] == 1, metrics["grasp_width"], gripper.max_opening)
    held = (metrics["sim_success"] == 1) & np.isfinite(metrics["final_width"])
    return np.where(held, np.clip(metrics["final_width"], 0.0, gripper.max_opening), predicted)


def _image_rows(
    params: JobParams,
    candidates: Candidates,
    sampled_id: np.ndarray,
    keep: np.ndarray,
    decided: Decision,
    store: MetricStore,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
) -> dict[str, np.ndarray]:
    """grasps.parquet columns of the kept grasps, projected into every image."""
    gripper = params.gripper
    centers, phis = candidates.centers[keep], candidates.phis[keep]
    metrics = store.values
    widths = stored_widths(metrics, gripper)[keep]
    # NaN where the noisy trials never ran (a coarse negative): null on disk.
    noisy_trials = store.aux.get("noisy_trials_aux", np.full(len(candidates), np.nan))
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
            "label": decided.label[keep],
            "stage": decided.stage[keep],
            "p_xgb": decided.p_xgb[keep],
            "p_svm": decided.p_svm[keep],
            **{name: metrics[name][keep] for name in METRIC_NAMES},
            "noisy_trials": noisy_trials[keep],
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
    evaluator: Evaluator | None = None,
) -> dict[str, Any]:
    """Annotate K objects and write them as one uncommitted shard, object by object (no more
    than one object's images are held in memory).

    ``evaluator`` is the job's evaluator as its driver loaded and verified it (Ray hands it
    over); without it the evaluator ``params.evaluator`` names is loaded here.

    Returns
    -------
    summary : dict with ``shard_id``, ``temp_dir`` (to commit), ``counts``, ``objects`` and
        ``seconds`` (the task's wall time: its objects and the shard's writing)
    """
    started = time.perf_counter()
    cache = Path(cache_dir) if cache_dir else None
    shard = _ShardBuilder(shard_id, params, dataset_root)
    for entry in entries:
        shard.add(process_object(entry, params, cache, evaluator=evaluator))
    temp_dir, counts = shard.finish()
    return {
        "shard_id": shard_id,
        "temp_dir": str(temp_dir),
        "counts": counts,
        "objects": shard.summaries,
        "seconds": time.perf_counter() - started,
    }


def write_results(
    shard_id: str, results: list[ObjectResult], params: JobParams, dataset_root: str
) -> tuple[Path, dict[str, int]]:
    """Write annotated objects as one uncommitted shard: its temporary folder and counts."""
    shard = _ShardBuilder(shard_id, params, dataset_root)
    for result in results:
        shard.add(result)
    return shard.finish()


class _ShardBuilder:
    """One shard's files, built as its objects are annotated: each object's images go to the
    shard's zarr store at once and are dropped; its grasp rows and object row wait for the
    tables, which are written at the end."""

    def __init__(self, shard_id: str, params: JobParams, dataset_root: str):
        self.writer = ShardWriter(
            new_temp_shard(dataset_root, shard_id), params.camera.height, params.camera.width
        )
        self.rows: list[dict[str, Any]] = []
        self.grasp_parts: list[dict[str, np.ndarray]] = []
        self.summaries: list[dict[str, Any]] = []

    def add(self, result: ObjectResult) -> None:
        index = len(self.rows)
        self.rows.append(result.row)
        self.summaries.append(
            {key: result.row.get(key) for key in ("object_id", "status", "error", "seconds")}
        )
        if result.depth is None:
            return
        first = self.writer.add_images(
            result.depth,
            result.intrinsics,
            result.extrinsics,
            np.full(len(result.depth), index, np.int32),
        )
        grasps = dict(result.grasps)
        grasps["image_id"] = grasps["image_id"] + first
        grasps["object_id"] = np.full(len(grasps["image_id"]), result.row["object_id"], object)
        self.grasp_parts.append(grasps)

    def finish(self) -> tuple[Path, dict[str, int]]:
        parts = self.grasp_parts
        grasps = (
            grasp_table({key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
            if parts
            else GRASPS_SCHEMA.empty_table()
        )
        path = self.writer.finish(grasps, object_table(self.rows))
        labels = grasps.column("label").to_numpy()
        counts = {
            "objects": len(self.rows),
            "failed": sum(row["status"] == "failed" for row in self.rows),
            "images": self.writer.images,
            "grasps": len(labels),
            "positives": int(labels.sum()),
            "trials": sum(row.get("n_trials") or 0 for row in self.rows),
            "candidates": sum(row.get("n_candidates") or 0 for row in self.rows),
        }
        return path, counts
