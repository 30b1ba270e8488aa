"""The automatic reference set of a corpus, built on Ray: one task per object, or per scene
when the spec makes scenes (``gmd expert-set reference``)."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import ray

from gmd.evaluator.expert_set import (
    NEGATIVE_RULE,
    POSITIVE_RULE,
    expert_table,
    write_expert_set,
)
from gmd.services.coordinator import LOST_WORKER_RETRIES
from gmd.services.raytasks import BoundedTasks, default_in_flight, init_ray
from gmd.workers.corpus import CorpusEntry
from gmd.workers.judge import JudgeParams
from gmd.workers.params import JobParams
from gmd.workers.reference import reference_item
from gmd.workers.scene_draws import job_items


def build_reference(
    entries: list[CorpusEntry],
    out: str | os.PathLike,
    params: JobParams,
    pool_size: int = 80,
    workers: int | None = None,
    address: str | None = None,
    cache_dir: str | None = None,
    on_object: Callable[[dict[str, Any]], None] | None = None,
    judge: JudgeParams = JudgeParams(),
) -> dict[str, Any]:
    """Label a stratified pool of every object's grasps by the independent judge: each
    corpus object alone, or, when ``params.spec`` makes scenes (``scene_objects``), each
    object of each scene where it lies among its neighbours (``reference_scene``).

    One Ray task per object (per scene), at most two per CPU in flight, collected with
    ``ray.wait``. A failed object (scene) is reported and left out; the set is written
    once, atomically.
    """
    init_ray(workers, address)
    task = ray.remote(num_cpus=1, max_retries=LOST_WORKER_RETRIES)(reference_item)
    params_ref = ray.put(params)
    tasks = BoundedTasks(
        lambda item: task.remote(item, params_ref, pool_size, cache_dir, judge),
        default_in_flight(),
    )
    items = job_items(entries, params.spec)
    for item in items:
        tasks.put(item)
    results = []
    for finished in tasks.finished():
        result = finished.value
        if finished.error is not None:  # the worker died more often than Ray retries
            result = {
                "object_id": finished.item.object_id,
                "status": "failed",
                "error": str(finished.error),
            }
        results.append(result)
        if on_object:
            on_object(result)
    order = {item.object_id: i for i, item in enumerate(items)}
    results.sort(key=lambda r: order[r["object_id"]])
    good = [r for r in results if r["status"] == "ok" and len(r["columns"]["object_id"])]
    if not good:
        raise ValueError("no object gave reference grasps; see the errors above")
    columns: dict[str, Any] = {}
    for key in good[0]["columns"]:
        parts = [r["columns"][key] for r in good]
        columns[key] = (
            [v for part in parts for v in part]
            if isinstance(parts[0], list)
            else np.concatenate(parts)
        )
    metadata = {
        "kind": "automatic reference labelled by the independent MuJoCo judge (not human labels)",
        "protocol": {
            "positive": POSITIVE_RULE,
            "negative": NEGATIVE_RULE,
            "success_threshold": judge.success_threshold,
            "attempts": judge.attempts,
            "pool_size": pool_size,
            **(
                {"scene_objects": params.spec.scene_objects, "scenes": len(items)}
                if params.spec.scene_range
                else {}
            ),
        },
        "judge": judge.to_dict(),
        "params": params.to_dict(),
    }
    table = expert_table(columns, metadata)
    write_expert_set(table, out)
    labels = np.asarray(columns["label"])
    return {
        "expert_set": str(Path(out).resolve()),
        "objects": len(entries),
        **({"scenes": len(items)} if params.spec.scene_range else {}),
        "failed": [
            {"object_id": r["object_id"], "error": r["error"]}
            for r in results
            if r["status"] != "ok"
        ],
        "rows": int(len(labels)),
        "positives": int(labels.sum()),
        "negatives": int(len(labels) - labels.sum()),
        "strata": dict(
            zip(
                *(a.tolist() for a in np.unique(columns["stratum"], return_counts=True)),
                strict=True,
            )
        ),
        "judge_outcomes": dict(
            sum((Counter(r.get("outcomes", {})) for r in good), Counter()).most_common()
        ),
        "seconds_per_object": [round(r.get("seconds", 0.0), 1) for r in results],
        "judge_seconds_per_object": [round(r.get("judge_seconds", 0.0), 1) for r in results],
    }
