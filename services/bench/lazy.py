"""``gmd bench lazy``: the lazy evaluator against exhaustive metrics on the same objects."""

from __future__ import annotations

import dataclasses
import datetime
import time
from typing import Any

import numpy as np

from gmd.schema.metrics import GROUP_SPECS
from gmd.services.bench import machine
from gmd.workers.corpus import demo_corpus
from gmd.workers.pipeline import JobParams, evaluator_for, label_grasps, object_metrics
from gmd.workers.sampling import SamplingParams


def bench_lazy(
    n_objects: int = 3,
    grid_step: float = 0.01,
    n_angles: int = 10,
    evaluator: str = "default",
    seed: int = 0,
) -> dict[str, Any]:
    """The lazy evaluator against exhaustive metrics on the same demo objects, side by side.

    Per object, in this process: (a) label lazily as ``gmd run`` does (the coarse tree asks
    for groups only where needed, then fill-in and the fine stage for coarse positives); (b)
    compute all 36 metrics for every candidate and label with the same evaluator. Reports
    the group computations, physics trials and seconds of each, the coarse stage's recall
    against the fine model's verdict on every grasp (exhaustive fine labels) and the
    agreement of the final labels.
    """
    params = JobParams(
        sampling=SamplingParams(grid_step=grid_step, n_angles=n_angles),
        seed=seed,
        evaluator=evaluator,
    )
    exhaustive_params = dataclasses.replace(params, groups=tuple(GROUP_SPECS))
    model = evaluator_for(evaluator)
    rows = []
    for entry in demo_corpus()[:n_objects]:
        runs = {}
        for name, job in (("lazy", params), ("exhaustive", exhaustive_params)):
            found = object_metrics(entry, job, None, {})
            store = found.store
            started = time.perf_counter()
            decided = label_grasps(store, job)
            seconds = time.perf_counter() - started
            runs[name] = {
                "seconds": seconds,
                "group_computations": int(sum(store.computed.values())),
                "trials": int(
                    store.computed["trial"]
                    + store.computed["shake"]
                    + job.metrics.robust_trials * store.computed["robust_trials"]
                ),
                "label": decided.label,
                "stage": decided.stage,
            }
            if name == "exhaustive":
                # The fine model's verdict on every grasp, as if there were no coarse stage.
                runs[name]["fine_all"] = model.fine_.accept(
                    *model.fine_.model_probabilities(store.matrix())
                )
        lazy, full = runs["lazy"], runs["exhaustive"]
        truth = full["fine_all"]
        passed = lazy["stage"] == "fine"
        rows.append(
            {
                "object": entry.object_id,
                "grasps": len(truth),
                "positives_exhaustive": int(full["label"].sum()),
                "fine_positives_without_coarse": int(truth.sum()),
                "positives_lazy": int(lazy["label"].sum()),
                "coarse_pass_rate": float(passed.mean()),
                "coarse_recall": float(passed[truth].mean()) if truth.any() else None,
                "label_agreement": float(np.mean(lazy["label"] == full["label"])),
                **{
                    f"{key}_{name}": runs[name][key]
                    for name in runs
                    for key in ("seconds", "group_computations", "trials")
                },
            }
        )
    total = {
        key: sum(r[key] for r in rows)
        for key in (
            "seconds_lazy",
            "seconds_exhaustive",
            "trials_lazy",
            "trials_exhaustive",
            "group_computations_lazy",
            "group_computations_exhaustive",
        )
    }
    recalls = [r["coarse_recall"] for r in rows if r["coarse_recall"] is not None]
    truth_total = sum(r["fine_positives_without_coarse"] for r in rows)
    return {
        "benchmark": "lazy",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "command": f"gmd bench lazy --objects {n_objects} --grid-step {grid_step} "
        f"--angles {n_angles}",
        "evaluator": {"id": model.evaluator_id_, "content_hash": model.content_hash_},
        "objects": rows,
        "totals": total,
        "trials_ratio": total["trials_exhaustive"] / max(total["trials_lazy"], 1),
        "seconds_ratio": total["seconds_exhaustive"] / max(total["seconds_lazy"], 1e-9),
        "coarse_recall_pooled": (
            sum(
                r["coarse_recall"] * r["fine_positives_without_coarse"]
                for r in rows
                if r["coarse_recall"]
            )
            / truth_total
            if truth_total
            else None
        ),
        "coarse_recall_per_object_min": min(recalls) if recalls else None,
        "label_agreement": float(
            sum(r["label_agreement"] * r["grasps"] for r in rows) / sum(r["grasps"] for r in rows)
        ),
    }
