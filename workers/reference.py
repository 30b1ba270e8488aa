"""Candidates for the automatic reference expert set: a stratified sample of one object's
grasps with all 36 metrics, labelled by the independent MuJoCo judge (``gmd.workers.judge``).

Computing every metric for every candidate (exhaustive mode) costs about twenty minutes per
object here; the set only needs grasps on both sides of the boundary, so it draws a pool
stratified by the cheap contacts group (half in force closure, where the boundary between
good and bad lies, a third with contacts but no force closure, the rest without contact),
computes everything for the pool and has the judge attempt each pooled grasp.

A scene's objects (``reference_scene``) are labelled where they lie: the scene is dropped
and settled as a job's is, each object's pool is drawn from its candidates there, its
metrics computed among its neighbours, and the judge attempts it in the whole scene.
"""

from __future__ import annotations

import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from gmd.evaluator.expert_set import POOL_STRATA, REFERENCE_ANNOTATOR
from gmd.schema.conventions import wrap_angle
from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES
from gmd.workers.corpus import CorpusEntry
from gmd.workers.judge import JudgeObject, JudgeParams
from gmd.workers.judge_attempts import judge_grasps, judge_labels
from gmd.workers.meshes import MeshRejected
from gmd.workers.objects import ObjectMetrics, object_metrics, object_rng
from gmd.workers.params import JobParams
from gmd.workers.scene_draws import SceneDraw
from gmd.workers.scene_pipeline import SceneObjectFailed, lay_out
from gmd.workers.time_limits import StageTimes


def reference_pool(
    force_closure: np.ndarray, contact: np.ndarray, size: int, rng
) -> tuple[np.ndarray, np.ndarray]:
    """A pool of ``size`` grasps: 1/2 in force closure, 1/3 with contacts but no force
    closure, the rest without contact (each share topped up by the others).

    Returns
    -------
    indices : (size,) int64, sorted
    strata : (size,) object, each grasp's stratum (POOL_STRATA)
    """
    strata = [
        np.flatnonzero(force_closure == 1),
        np.flatnonzero((contact == 1) & (force_closure != 1)),
        np.flatnonzero(contact != 1),
    ]
    wanted = [size // 2, size // 3, size - size // 2 - size // 3]
    taken = [min(w, len(s)) for w, s in zip(wanted, strata, strict=True)]
    spare = size - sum(taken)
    for i, stratum in enumerate(strata):
        extra = min(spare, len(stratum) - taken[i])
        taken[i] += extra
        spare -= extra
    parts = [rng.choice(s, size=t, replace=False) for s, t in zip(strata, taken, strict=True)]
    indices = np.concatenate(parts).astype(np.int64)
    names = np.repeat(np.asarray(POOL_STRATA, dtype=object), taken)
    order = np.argsort(indices)
    return indices[order], names[order]


def reference_item(
    item: CorpusEntry | SceneDraw,
    params: JobParams,
    pool_size: int,
    cache_dir: str | None = None,
    judge: JudgeParams = JudgeParams(),
) -> dict[str, Any]:
    """The reference rows of one corpus object alone, or of one scene's objects."""
    if isinstance(item, SceneDraw):
        return reference_scene(item, params, pool_size, cache_dir, judge)
    return reference_object(item, params, pool_size, cache_dir, judge)


def reference_object(
    entry: CorpusEntry,
    params: JobParams,
    pool_size: int,
    cache_dir: str | None = None,
    judge: JudgeParams = JudgeParams(),
) -> dict[str, Any]:
    """The reference rows of one object, or its failure.

    Returns
    -------
    result : dict with ``object_id``, ``status`` ("ok"/"failed"), ``error``, ``seconds``
        (in all) and ``judge_seconds``, ``pool`` (grasps fully computed), ``outcomes`` (the
        judge's attempts by outcome) and ``columns`` (expert-set columns of the pool)
    """

    def label() -> dict[str, Any]:
        found = object_metrics(entry, params, Path(cache_dir) if cache_dir else None)
        prepared = found.prepared
        obj = JudgeObject.from_mesh(prepared.mesh, prepared.mass, prepared.com)
        return _judged_pool(entry, entry.object_id, found, obj, params, pool_size, cache_dir, judge)

    return _guarded(entry.object_id, label)


def reference_scene(
    draw: SceneDraw,
    params: JobParams,
    pool_size: int,
    cache_dir: str | None = None,
    judge: JudgeParams = JudgeParams(),
) -> dict[str, Any]:
    """The reference rows of every object of one scene, each labelled where it lies, or the
    scene's failure (one object that cannot be prepared fails its scene).

    The scene is the one a job with the same spec makes (``settle_scene``). Each object
    gets a pool of ``pool_size`` grasps from its candidates there; their metrics are
    computed among its neighbours (the trials carry them, the clearance counts them) and
    the judge attempts them in the whole scene. Hidden objects are labelled too: a
    reference set wants grasps on both sides of the boundary, not what a camera sees.

    Returns
    -------
    result : as ``reference_object``'s, ``object_id`` the scene's id; the columns carry
        ``scene_id``, and each grasp is in the scene's frame (where its object lies)
    """

    def label() -> dict[str, Any]:
        laid = lay_out(draw, params, Path(cache_dir) if cache_dir else None, StageTimes())
        judged = [JudgeObject.from_mesh(p.mesh, p.mass, p.com) for p in laid.prepared]
        transforms = laid.scene.transforms
        parts = []
        for k, entry in enumerate(draw.entries):
            others = [j for j in range(len(judged)) if j != k]
            part = _judged_pool(
                entry,
                f"{draw.object_id}/{entry.object_id}",
                laid.metrics(k, params, StageTimes()),
                judged[k],
                params,
                pool_size,
                cache_dir,
                judge,
                [(judged[j], transforms[j]) for j in others],
                transforms[k],
            )
            part["columns"]["scene_id"] = [draw.object_id] * part["pool"]
            parts.append(part)
        return {
            "judge_seconds": sum(p["judge_seconds"] for p in parts),
            "outcomes": dict(sum((Counter(p["outcomes"]) for p in parts), Counter())),
            "pool": sum(p["pool"] for p in parts),
            "columns": {
                key: _joined([p["columns"][key] for p in parts]) for key in parts[0]["columns"]
            },
        }

    return _guarded(draw.object_id, label)


def _guarded(item_id: str, label) -> dict[str, Any]:
    """``label()``'s result with the item's id, status and time; a failure fails this item
    alone, with its reason."""
    started = time.perf_counter()
    result: dict[str, Any] = {"object_id": item_id, "status": "ok", "error": None}
    try:
        result.update(label())
    except MeshRejected as error:
        result.update(status="failed", error=str(error))
    except SceneObjectFailed as failure:  # a scene's object, named
        result.update(status="failed", error=f"{failure.entry.object_id}: {failure.reason}")
    except Exception as error:  # one item's failure must not cost the set
        last = traceback.extract_tb(error.__traceback__)[-1]
        result.update(
            status="failed",
            error=f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})",
        )
    result["seconds"] = time.perf_counter() - started
    return result


def _joined(parts: list) -> list | np.ndarray:
    return (
        [v for part in parts for v in part] if isinstance(parts[0], list) else np.concatenate(parts)
    )


def _judged_pool(
    entry: CorpusEntry,
    draws_name: str,
    found: ObjectMetrics,
    obj: JudgeObject,
    params: JobParams,
    pool_size: int,
    cache_dir: str | None,
    judge: JudgeParams,
    neighbours: list = (),
    transform: np.ndarray | None = None,
) -> dict[str, Any]:
    """One object's stratified pool with every metric, attempted by the judge (as prepared
    in ``obj``, where ``transform`` puts it among ``neighbours``); its random draws are
    named by ``draws_name``."""
    store = found.store
    rng = object_rng(params.spec.seed, f"reference:{draws_name}")
    values = store.values
    pool, strata = reference_pool(
        store.aux["force_closure"], values["contact_found"], pool_size, rng
    )
    store.compute_all(GROUP_SPECS, pool)
    centers = found.candidates.centers[pool]
    phis = wrap_angle(found.candidates.phis[pool])
    judged = time.perf_counter()
    rates, outcomes = judge_grasps(
        obj,
        np.column_stack([centers, phis]),
        params.gripper,
        judge,
        object_rng(params.spec.seed, f"judge:{draws_name}"),
        Path(cache_dir) if cache_dir else None,
        neighbours,
        transform,
    )
    n = len(pool)
    return {
        "judge_seconds": time.perf_counter() - judged,
        "outcomes": dict(outcomes),
        "pool": n,
        "columns": {
            "object_id": [entry.object_id] * n,
            "source": [entry.recorded_source] * n,
            "x": centers[:, 0],
            "y": centers[:, 1],
            "z": centers[:, 2],
            "phi": phis,
            "label": judge_labels(rates, judge),
            "judge_success_rate": rates,
            "annotator": [REFERENCE_ANNOTATOR] * n,
            "origin": ["reference-auto"] * n,
            "stratum": list(strata),
            **{name: values[name][pool] for name in METRIC_NAMES},
        },
    }
