"""The per-object pipeline and the shard task that runs it for K objects.

load -> normalise -> sample -> contacts -> centre (``gmd.workers.objects``) -> label (the
evaluator's coarse tree walks the grasps lazily, fill-in and the fine stage for what it
passes) -> balance -> render -> project. Each stage returns what it made; the object's
``ObjectResult`` is assembled from them once. A failing object becomes a ``failed`` record
with its reason; it never fails the shard.
"""

from __future__ import annotations

import dataclasses
import json
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gmd.evaluator.decision import FINE, UNLABELLED, Decision
from gmd.evaluator.registry import Decider, cached_evaluator
from gmd.schema.conventions import project_grasps, wrap_angle
from gmd.schema.files import redact_paths
from gmd.schema.metrics import METRIC_NAMES
from gmd.schema.shards import ShardBuilder, ShardSummary
from gmd.schema.tables import ObjectRecord
from gmd.workers.balance import balance
from gmd.workers.corpus import CorpusEntry
from gmd.workers.fill_in import EvenFillIn, RankedFillIn
from gmd.workers.meshes import MeshRejected
from gmd.workers.metrics import MetricStore
from gmd.workers.objects import ObjectMetrics, object_metrics, object_rng
from gmd.workers.params import JobParams
from gmd.workers.physics import discard_worlds
from gmd.workers.rendering import renderer_for, sample_cameras
from gmd.workers.sampling import Candidates
from gmd.workers.scene_draws import SceneDraw
from gmd.workers.time_limits import ObjectTimeout, StageTimes, time_limit
from gmd.workers.trials import TrialCounts

# The stages ``StageTimes.flat`` reports besides the metric groups (contacts, ...).
TIMED_STAGES = ("prepare", "sample", "centre", "evaluator", "balance", "render", "project")


@dataclass(frozen=True)
class ObjectImages:
    """An object's depth images and their cameras.

    Attributes
    ----------
    depth : (v, h, w) float32, metres along the camera z axis, 0 where nothing was hit
    intrinsics : (v, 3, 3) float64, pixels
    extrinsics : (v, 4, 4) float64, world-to-camera, OpenCV convention
    """

    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray


@dataclass(frozen=True)
class ObjectResult:
    """Everything the pipeline made of one object.

    Attributes
    ----------
    record : ObjectRecord, its row of objects.parquet
    images : ObjectImages, None when it failed
    grasps : grasps.parquet columns of its kept grasps in every image (``image_id`` counts
        its own images from 0), None when it failed
    trials : TrialCounts, the physics trials its labels took
    times : StageTimes, wall seconds per stage and metric group (``gmd bench pipeline``)
    group_candidates : Counter group -> candidates that group was computed for
    """

    record: ObjectRecord
    images: ObjectImages | None = None
    grasps: dict[str, np.ndarray] | None = None
    trials: TrialCounts = field(default_factory=TrialCounts)
    times: StageTimes = field(default_factory=StageTimes)
    group_candidates: Counter[str] = field(default_factory=Counter)


def process_object(
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None = None,
    decider: Decider | None = None,
    registry: Path | None = None,
) -> ObjectResult:
    """Run the whole pipeline for one object; failures come back as a failed record.

    ``decider`` is the job's evaluator, already loaded; without it the one the spec names
    is loaded here (once per process), looked up in ``registry``
    (``gmd.evaluator.registry``). The object fails, with its reason, after
    ``params.limits.object_seconds``.
    """
    started, cpu_started = time.perf_counter(), time.process_time()
    decider = decider or cached_evaluator(params.spec.evaluator, registry, params.gripper.friction)
    try:
        with time_limit(params.limits.object_seconds):
            result = _annotate(entry, params, cache_dir, decider)
    except ObjectTimeout as error:
        discard_worlds()
        result = ObjectResult(_failed(entry, str(error)))
    except MeshRejected as error:
        result = ObjectResult(_failed(entry, str(error)))
    except Exception as error:  # a bug or a native failure must not cost the shard
        discard_worlds()
        result = ObjectResult(_failed(entry, failure_reason(error)))
    record = dataclasses.replace(
        result.record,
        # The reason is read by whoever reads the dataset: file names, no paths of this machine.
        error=redact_paths(result.record.error),
        seconds=time.perf_counter() - started,
        cpu_seconds=time.process_time() - cpu_started,
    )
    return dataclasses.replace(result, record=record)


def failure_reason(error: Exception) -> str:
    """An unexpected error as an object's reason: its type, message and where it rose."""
    last = traceback.extract_tb(error.__traceback__)[-1]
    return f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})"


def _failed(entry: CorpusEntry, reason: str) -> ObjectRecord:
    return ObjectRecord(entry.object_id, entry.recorded_source, status="failed", error=reason)


def label_grasps(store: MetricStore, params: JobParams, decider: Decider) -> Decision:
    """Label every candidate of an object: the decider decides, lazily, over the store.

    In an analysis run (``params.spec.groups``) those groups are computed for every
    candidate first; the decider's lazy walk and fill-in then compute only what is still
    missing, so the labels are the ones a plain job gives. The fill-in covers at most
    ``params.spec.fill_in_budget`` coarse positives (analysis runs: all), chosen by
    ``fill_in_for`` with a generator of the object's own (so the choice does not depend on
    sharding or on other draws).
    """
    spec = params.spec
    if spec.groups:
        store.compute_all(spec.groups)
    fill_in = None
    if spec.fill_in_budget and not spec.groups:
        rng = object_rng(spec.seed, f"{store.context.object_id}\0fill-in")
        fill_in = fill_in_for(store.context.candidates, params, rng)
    return decider.decide(
        store,
        fill_in=fill_in,
        sequential=params.sequential_trials,
        operating_point=spec.operating_point,
    )


def fill_in_for(
    candidates: Candidates, params: JobParams, rng: np.random.Generator
) -> RankedFillIn | EvenFillIn:
    """The job's fill-in (``spec.fill_in``) over an object's candidates."""
    spec = params.spec
    if spec.fill_in == "even":
        return EvenFillIn(candidates, spec.fill_in_budget, params.gripper.max_opening / 2, rng)
    return RankedFillIn.for_job(
        candidates,
        spec.fill_in_budget,
        spec.fill_in_target,
        params.sampling.grid_step,
        params.sampling.n_angles,
        rng,
    )


def _annotate(
    entry: CorpusEntry, params: JobParams, cache_dir: Path | None, decider: Decider
) -> ObjectResult:
    times = StageTimes()
    rng = object_rng(params.spec.seed, entry.object_id)
    found = object_metrics(entry, params, cache_dir, times)
    store = found.store
    with times.stage("labelling"):
        decided = label_grasps(store, params, decider)
    times.groups.update(store.seconds)
    with times.stage("balance"):
        if params.spec.groups:
            keep = np.arange(len(found.candidates))
        else:
            keep = balance(decided.label, decided.rejected_by, rng, params.spec.negatives_floor)
    with times.stage("render"):
        images = render_object(found, params, rng)
    with times.stage("project"):
        grasps = project_kept(params, found, keep, decided, images)
    trials = store.context.trials
    computed = Counter(store.computed)
    computed["contacts"] = len(found.sampled)  # before centring, outside the store
    record = object_record(entry, found, keep, decided, trials)
    return ObjectResult(record, images, grasps, trials, times, computed)


def object_record(
    entry: CorpusEntry,
    found: ObjectMetrics,
    keep: np.ndarray,
    decided: Decision,
    trials: TrialCounts,
) -> ObjectRecord:
    prepared, metrics = found.prepared, found.store.values
    kept_labels = decided.label[keep]
    return ObjectRecord(
        object_id=entry.object_id,
        source=entry.recorded_source,
        content_hash=found.entry.content_hash,
        scale=prepared.scale,
        pose=prepared.pose.ravel().tolist(),
        mass=prepared.mass,
        n_candidates=len(found.sampled),
        n_unique=len(found.candidates),
        n_positive=int(kept_labels.sum()),
        n_negative=int(len(keep) - kept_labels.sum()),
        n_filled_in=int(np.sum(decided.stage == FINE)),
        n_unlabelled=int(np.sum(decided.stage == UNLABELLED)),
        n_trials=trials.trials,
        n_invalid_trials=trials.n_invalid,
        invalid_reasons=json.dumps(trials.by_reason()),
        # Positives whose stored width is the trial's, not the predicted contacts' (> 5 mm).
        n_width_corrected=int(
            np.sum(
                (kept_labels == 1)
                & (np.abs(metrics["grasp_width"][keep] - metrics["final_width"][keep]) > 0.005)
            )
        ),
    )


def render_object(found: ObjectMetrics, params: JobParams, rng) -> ObjectImages:
    """The object's depth images from the job's random viewpoints, table included."""
    camera, mesh = params.camera, found.prepared.mesh
    intrinsics, extrinsics = sample_cameras(mesh.bounds.mean(axis=0), rng, camera)
    renderer = renderer_for(camera.width, camera.height)
    depth = renderer.render(mesh, intrinsics, extrinsics, camera.table_size)
    return ObjectImages(depth, intrinsics, extrinsics)


def stored_widths(metrics: dict[str, np.ndarray], gripper) -> np.ndarray:
    """The opening written for each grasp: where the nominal trial held the object, the jaw
    opening it held it at (``final_width``); otherwise the predicted contacts' width, and
    the full opening without contacts. A positive whose jaws stopped elsewhere than the
    predicted contacts (the trial found other surfaces) so gets the width it really has."""
    predicted = np.where(metrics["contact_found"] == 1, metrics["grasp_width"], gripper.max_opening)
    held = (metrics["sim_success"] == 1) & np.isfinite(metrics["final_width"])
    return np.where(held, np.clip(metrics["final_width"], 0.0, gripper.max_opening), predicted)


def project_kept(
    params: JobParams,
    found: ObjectMetrics,
    keep: np.ndarray,
    decided: Decision,
    images: ObjectImages,
) -> dict[str, np.ndarray]:
    """grasps.parquet columns of the kept grasps, projected into every image."""
    gripper, store = params.gripper, found.store
    centers, phis = found.candidates.centers[keep], found.candidates.phis[keep]
    metrics = store.values
    widths = stored_widths(metrics, gripper)[keep]
    # NaN where the noisy trials never ran (a coarse negative): null on disk.
    noisy_trials = store.aux.get("noisy_trials_aux", np.full(len(store), np.nan))
    per_grasp = {
        "candidate_id": found.sampled_id[keep],
        "x": centers[:, 0],
        "y": centers[:, 1],
        "z": centers[:, 2],
        "phi": wrap_angle(phis),
        "width": widths,
        "label": decided.label[keep],
        "stage": decided.stage[keep],
        "p_xgb": decided.p_xgb[keep],
        "p_svm": decided.p_svm[keep],
        "quality": decided.quality[keep],
        **{name: metrics[name][keep] for name in METRIC_NAMES},
        "noisy_trials": noisy_trials[keep],
    }
    views = len(images.extrinsics)
    columns = {key: np.tile(values, views) for key, values in per_grasp.items()}
    columns["image_id"] = np.repeat(np.arange(views, dtype=np.int32), len(keep))
    projected = [
        project_grasps(
            centers, phis, widths, gripper.finger_width, images.intrinsics[i], images.extrinsics[i]
        )
        for i in range(views)
    ]
    for key in ("u", "v", "angle", "width_px", "jaw_px"):
        columns[key] = np.concatenate([p[key] for p in projected])
    return columns


def process_shard(
    shard_id: str,
    entries: list,
    params: JobParams,
    dataset_root: str,
    cache_dir: str | None = None,
    decider: Decider | None = None,
) -> ShardSummary:
    """Annotate K objects (or K scenes, ``SceneDraw`` entries) and write them as one
    uncommitted shard, one by one (no more than one object's or scene's images are held in
    memory).

    ``decider`` is the job's evaluator as its driver loaded and verified it (Ray hands it
    over); without it the evaluator the spec names is loaded here.
    """
    # The scenes' module builds on this one's stages: imported here, not at the top.
    from gmd.workers.scene_pipeline import process_scene

    started = time.perf_counter()
    cache = Path(cache_dir) if cache_dir else None
    shard = _shard_builder(shard_id, params, dataset_root)
    for entry in entries:
        if isinstance(entry, SceneDraw):
            decider = decider or cached_evaluator(
                params.spec.evaluator, None, params.gripper.friction
            )
            result = process_scene(entry, params, cache, decider)
            images = result.images
            if images is None:
                shard.add_scene(result.records)
            else:
                shard.add_scene(
                    result.records,
                    images.depth,
                    images.instance,
                    images.intrinsics,
                    images.extrinsics,
                    result.grasps,
                )
        else:
            _add(shard, process_object(entry, params, cache, decider))
    return shard.finish(time.perf_counter() - started)


def write_results(
    shard_id: str, results: list[ObjectResult], params: JobParams, dataset_root: str
) -> ShardSummary:
    """Write annotated objects as one uncommitted shard."""
    shard = _shard_builder(shard_id, params, dataset_root)
    for result in results:
        _add(shard, result)
    return shard.finish()


def _shard_builder(shard_id: str, params: JobParams, dataset_root: str) -> ShardBuilder:
    return ShardBuilder(shard_id, dataset_root, params.camera.height, params.camera.width)


def _add(shard: ShardBuilder, result: ObjectResult) -> None:
    images = result.images
    if images is None:
        shard.add(result.record)
    else:
        shard.add(result.record, images.depth, images.intrinsics, images.extrinsics, result.grasps)
