"""A cluttered scene through the pipeline.

The scene's objects are prepared as single objects are (sandboxed, cached), dropped and
settled together (``gmd.workers.scenes``), and rendered with instance masks. Each object
that shows in a view then goes through the single-object stages, posed where it lies:
candidates sampled on it, contacts on its own surface, the collision group's clearance
over it and its neighbours, and trials with every neighbour in the world (a touched,
dragged or lifted neighbour fails the trial). Its kept grasps are projected into the
scene's views. An object that cannot be prepared fails its scene, with its reason.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh

from gmd.evaluator.decision import Decision
from gmd.evaluator.registry import Decider
from gmd.schema.files import redact_paths
from gmd.schema.tables import ObjectRecord
from gmd.workers.balance import balance
from gmd.workers.corpus import CorpusEntry
from gmd.workers.meshes import MeshRejected
from gmd.workers.objects import (
    ObjectMetrics,
    PreparedEntry,
    metrics_of,
    object_rng,
    prepare_entry,
)
from gmd.workers.params import JobParams
from gmd.workers.physics import discard_worlds
from gmd.workers.pipeline import failure_reason, label_grasps, object_record, project_kept
from gmd.workers.preparation import PreparedObject
from gmd.workers.scene_draws import SceneDraw
from gmd.workers.scenes import Scene, SceneImages, render_scene, settle_scene
from gmd.workers.time_limits import ObjectTimeout, StageTimes, time_limit
from gmd.workers.trials import TrialCounts

# An object shows in a view when it covers at least this many pixels of it.
MIN_VISIBLE_PIXELS = 20


@dataclass(frozen=True)
class SceneResult:
    """Everything the pipeline made of one scene.

    Attributes
    ----------
    scene : Scene, as recorded; None when it failed before settling
    records : one ObjectRecord per object of the draw, in its order, with the scene's id
    images : SceneImages, None when it failed
    grasps : grasps.parquet columns of every object's kept grasps in the scene's views
        (``image_id`` counts the views from 0), None when it failed
    """

    draw: SceneDraw
    records: list[ObjectRecord]
    scene: Scene | None = None
    images: SceneImages | None = None
    grasps: dict[str, np.ndarray] | None = None
    trials: TrialCounts = field(default_factory=TrialCounts)
    times: StageTimes = field(default_factory=StageTimes)
    group_candidates: Counter[str] = field(default_factory=Counter)


def process_scene(
    draw: SceneDraw, params: JobParams, cache_dir: Path | None, decider: Decider
) -> SceneResult:
    """Make and label one scene; a failure fails the scene, with its reason, never the shard.
    The scene may take its objects' time limits together."""
    started, cpu_started = time.perf_counter(), time.process_time()
    try:
        with time_limit(params.limits.object_seconds * len(draw.entries)):
            result = _annotate_scene(draw, params, cache_dir, decider)
    except ObjectTimeout as error:
        discard_worlds()
        result = _failed(draw, str(error))
    except SceneObjectFailed as failure:
        result = _failed(draw, failure.reason, failure.entry)
    except Exception as error:  # a bug or a native failure must not cost the shard
        discard_worlds()
        result = _failed(draw, failure_reason(error))
    seconds = (time.perf_counter() - started) / max(len(result.records), 1)
    cpu = (time.process_time() - cpu_started) / max(len(result.records), 1)
    # A scene's time is shared among its objects: each record carries its share.
    records = [
        dataclasses.replace(r, error=redact_paths(r.error), seconds=seconds, cpu_seconds=cpu)
        for r in result.records
    ]
    return dataclasses.replace(result, records=records)


class SceneObjectFailed(Exception):
    """An object of a scene that cannot be prepared: ``entry`` and its ``reason``."""

    def __init__(self, entry: CorpusEntry, reason: str):
        super().__init__(reason)
        self.entry, self.reason = entry, reason


def _failed(draw: SceneDraw, reason: str, culprit: CorpusEntry | None = None) -> SceneResult:
    sid = draw.object_id
    records = []
    for entry in draw.entries:
        why = (
            reason
            if culprit is None or entry == culprit
            else (f"its scene failed: {culprit.object_id}: {reason}")
        )
        records.append(
            ObjectRecord(entry.object_id, entry.recorded_source, sid, status="failed", error=why)
        )
    return SceneResult(draw, records)


def prepare_scene(
    draw: SceneDraw, params: JobParams, cache_dir: Path | None, times: StageTimes
) -> list[PreparedEntry]:
    """Every object of the draw prepared (sandboxed, cached), in its order.

    Raises
    ------
    SceneObjectFailed
        naming the object whose mesh was rejected, and why
    """
    ready = []
    with times.stage("prepare"):
        for entry in draw.entries:
            try:
                ready.append(prepare_entry(entry, params, cache_dir))
            except MeshRejected as error:
                raise SceneObjectFailed(entry, str(error)) from None
    return ready


def posed(prepared: PreparedObject, transform: np.ndarray) -> PreparedObject:
    """``prepared`` moved by ``transform`` (where it lies in a scene)."""
    return dataclasses.replace(
        prepared,
        mesh=prepared.mesh.copy().apply_transform(transform),
        pose=transform @ prepared.pose,
        com=(transform @ np.append(prepared.com, 1.0))[:3],
        body_pose=transform @ prepared.body_pose,
    )


@dataclass
class LaidScene:
    """A draw's objects prepared, dropped, settled and posed where they lie.

    Attributes
    ----------
    ready : each object as prepared (alone at the table centre), in the draw's order
    scene : the settled Scene, as recorded
    lying : each prepared object moved to where it lies
    """

    draw: SceneDraw
    ready: list[PreparedEntry]
    scene: Scene
    lying: list[PreparedObject]

    @property
    def prepared(self) -> list[PreparedObject]:
        return [r.prepared for r in self.ready]

    @cached_property
    def obstacles(self) -> trimesh.Trimesh:
        """Every object's mesh where it lies, as one (the clearance's obstacles)."""
        return trimesh.util.concatenate([p.mesh for p in self.lying])

    def metrics(self, k: int, params: JobParams, times: StageTimes) -> ObjectMetrics:
        """Object ``k``'s candidates and metric store where it lies, among the others
        (``metrics_of`` with its neighbours and the scene's obstacles); its random draws
        are its own in this scene, apart from another's."""
        entry = self.draw.entries[k]
        own = dataclasses.replace(entry, object_id=f"{self.draw.object_id}/{entry.object_id}")
        neighbours = tuple(
            (p.collision_path, p.mass, p.body_pose) for j, p in enumerate(self.lying) if j != k
        )
        placed = PreparedEntry(self.ready[k].content_hash, self.lying[k])
        return metrics_of(own, placed, params, times, neighbours, self.obstacles)


def lay_out(
    draw: SceneDraw, params: JobParams, cache_dir: Path | None, times: StageTimes
) -> LaidScene:
    """Prepare the draw's objects and settle them together (``settle_scene``): the scene a
    job with ``params`` makes of ``draw``.

    Raises
    ------
    SceneObjectFailed
        naming the object whose mesh was rejected, and why
    """
    ready = prepare_scene(draw, params, cache_dir, times)
    with times.stage("settle"):
        scene = settle_scene(
            draw.index,
            params.spec.seed,
            list(draw.entries),
            [r.prepared for r in ready],
            params.gripper,
        )
    lying = [posed(r.prepared, t) for r, t in zip(ready, scene.transforms, strict=True)]
    return LaidScene(draw, ready, scene, lying)


def _annotate_scene(
    draw: SceneDraw, params: JobParams, cache_dir: Path | None, decider: Decider
) -> SceneResult:
    times = StageTimes()
    laid = lay_out(draw, params, cache_dir, times)
    ready, scene, lying = laid.ready, laid.scene, laid.lying
    sid, seed = draw.object_id, params.spec.seed
    with times.stage("render"):
        images = render_scene(
            [p.mesh for p in lying], object_rng(seed, f"{sid}\0views"), params.camera
        )
    shows = images.visible(MIN_VISIBLE_PIXELS).any(axis=0)
    records, parts = [], []
    trials, computed = TrialCounts(), Counter()
    for k, entry in enumerate(draw.entries):
        scene_fields = {
            "scene_id": sid,
            "scene_pose": scene.transforms[k].ravel().tolist(),
            "scene_resting": bool(scene.resting[k]),
        }
        if k >= len(shows) or not shows[k]:  # hidden under others or out of every view
            records.append(ObjectRecord(entry.object_id, entry.recorded_source, **scene_fields))
            continue
        found = laid.metrics(k, params, times)
        with times.stage("labelling"):
            decided = among_neighbours(label_grasps(found.store, params, decider), found.store)
        times.groups.update(found.store.seconds)
        with times.stage("balance"):
            rng = object_rng(seed, f"{sid}\0{entry.object_id}")
            keep = balance(decided.label, decided.rejected_by, rng, params.spec.negatives_floor)
        with times.stage("project"):
            columns = _shown_at_centre(
                project_kept(params, found, keep, decided, images), images, k
            )
        columns["object_id"] = np.full(len(columns["u"]), entry.object_id, object)
        parts.append(columns)
        object_trials = found.store.context.trials
        trials.merge(object_trials)
        computed.update(found.store.computed)
        computed["contacts"] += len(found.sampled)
        record = object_record(entry, found, keep, decided, object_trials)
        # The prepared pose (alone at the table centre); scene_pose says where it lies.
        records.append(
            dataclasses.replace(
                record, pose=ready[k].prepared.pose.ravel().tolist(), **scene_fields
            )
        )
    grasps = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]} if parts else None
    return SceneResult(draw, records, scene, images, grasps, trials, times, computed)


def among_neighbours(decided: Decision, store) -> Decision:
    """The labels with a veto for clutter: a positive whose nominal trial came down on
    something (``approach_collision``) or moved a neighbour (``neighbour_disturbed_aux``),
    or whose swept fingers and palm meet the object or a neighbour (``approach_clearance``
    below 0), is a negative, rejected by the fine stage.

    The evaluator was trained on single objects, where these go together with a negative
    label; among neighbours it kept such grasps (9 of 114 positives of a 12-scene run met a
    neighbour on the way down, each one with its nominal trial's approach collided).
    """
    values, aux = store.values, store.aux
    disturbed = aux.get("neighbour_disturbed_aux", np.full(len(store), np.nan))
    with np.errstate(invalid="ignore"):
        blocked = (
            (values["approach_collision"] == 1)
            | (disturbed == 1)
            | (values["approach_clearance"] < 0)
        )
    veto = (decided.label == 1) & blocked
    if not veto.any():
        return decided
    label, rejected_by = decided.label.copy(), decided.rejected_by.copy()
    label[veto], rejected_by[veto] = 0, "fine"
    return dataclasses.replace(decided, label=label, rejected_by=rejected_by)


def _shown_at_centre(
    columns: dict[str, np.ndarray], images: SceneImages, k: int
) -> dict[str, np.ndarray]:
    """The rows of views where the grasp's centre pixel shows object ``k`` or the table,
    not another object (there the pixel belongs to the object in front)."""
    views, height, width = images.instance.shape
    u = np.clip(np.rint(columns["u"]).astype(int), 0, width - 1)
    v = np.clip(np.rint(columns["v"]).astype(int), 0, height - 1)
    inside = (columns["u"] >= -0.5) & (columns["u"] < width - 0.5)
    inside &= (columns["v"] >= -0.5) & (columns["v"] < height - 0.5)
    seen = images.instance[columns["image_id"], v, u]
    keep = inside & ((seen == k + 1) | (seen == 0))
    return {key: values[keep] for key, values in columns.items()}
