"""Candidates for the automatic reference expert set: a stratified sample of one object's
grasps with all 36 metrics, labelled by the independent MuJoCo judge (``gmd.workers.judge``).

Computing every metric for every candidate (exhaustive mode) costs about twenty minutes per
object here; the set only needs grasps on both sides of the boundary, so it draws a pool
stratified by the cheap contacts group (half in force closure, where the boundary between
good and bad lies, a third with contacts but no force closure, the rest without contact),
computes everything for the pool and has the judge attempt each pooled grasp.
"""

from __future__ import annotations

import time
import traceback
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
from gmd.workers.objects import object_metrics, object_rng
from gmd.workers.params import JobParams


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
    started = time.perf_counter()
    result: dict[str, Any] = {"object_id": entry.object_id, "status": "ok", "error": None}
    try:
        found = object_metrics(entry, params, Path(cache_dir) if cache_dir else None)
        store = found.store
        rng = object_rng(params.spec.seed, f"reference:{entry.object_id}")
        values = store.values
        pool, strata = reference_pool(
            store.aux["force_closure"], values["contact_found"], pool_size, rng
        )
        store.compute_all(GROUP_SPECS, pool)
        centers = found.candidates.centers[pool]
        phis = wrap_angle(found.candidates.phis[pool])
        judged = time.perf_counter()
        prepared = found.prepared
        rates, outcomes = judge_grasps(
            JudgeObject.from_mesh(prepared.mesh, prepared.mass, prepared.com),
            np.column_stack([centers, phis]),
            params.gripper,
            judge,
            object_rng(params.spec.seed, f"judge:{entry.object_id}"),
            Path(cache_dir) if cache_dir else None,
        )
        result["judge_seconds"] = time.perf_counter() - judged
        result["outcomes"] = dict(outcomes)
        n = len(pool)
        result["pool"] = n
        result["columns"] = {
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
        }
    except MeshRejected as error:
        result.update(status="failed", error=str(error))
    except Exception as error:  # one object's failure must not cost the set
        last = traceback.extract_tb(error.__traceback__)[-1]
        result.update(
            status="failed",
            error=f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})",
        )
    result["seconds"] = time.perf_counter() - started
    return result
