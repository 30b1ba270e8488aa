"""``gmd bench lazy``: the job's labelling against the full protocol on the same objects."""

from __future__ import annotations

import datetime
import time
from typing import Any

import numpy as np

from gmd.benchmarks import machine
from gmd.evaluator.decision import FINE
from gmd.evaluator.registry import cached_evaluator
from gmd.workers.corpus import demo_corpus
from gmd.workers.job import JOB_DEFAULTS
from gmd.workers.objects import object_metrics
from gmd.workers.params import JobParams
from gmd.workers.pipeline import label_grasps

RUNS = ("exhaustive", "sequential", "job")


def bench_lazy(
    n_objects: int = 3,
    grid_step: float = 0.01,
    n_angles: int = 10,
    evaluator: str = "default",
    seed: int = 0,
    first: int = 0,
    fill_in_budget: int = JOB_DEFAULTS.fill_in_budget,
) -> dict[str, Any]:
    """Three labellings of the same demo objects, side by side in this process.

    Per object: (a) ``exhaustive``, the full protocol: all 36 metrics for every candidate,
    every noisy trial, then the evaluator; (b) ``sequential``: the lazy coarse walk, every
    coarse positive filled in, its noisy trials stopped once they cannot change its label;
    (c) ``job``: as a job labels by default, (b) within a fill-in budget of
    ``fill_in_budget`` grasps. Reports trials and seconds of each, the coarse stage's recall
    against the fine model's verdict on every grasp (the exhaustive metrics), and how often
    (b)'s labels differ from (a)'s, over all grasps and over the coarse positives (what the
    sequential rule decided).
    """
    base = JobParams.of(grid_step=grid_step, angles=n_angles, seed=seed, evaluator=evaluator)
    jobs = {
        "exhaustive": base.with_options(exhaustive=True, fill_in_budget=0),
        "sequential": base.with_options(fill_in_budget=0),
        "job": base.with_options(fill_in_budget=fill_in_budget),
    }
    model = cached_evaluator(evaluator, None, base.gripper.friction)
    rows = []
    for entry in demo_corpus()[first : first + n_objects]:
        runs = {}
        for name, job in jobs.items():
            store = object_metrics(entry, job, None).store
            started = time.perf_counter()
            decided = label_grasps(store, job, model)
            runs[name] = {
                "seconds": time.perf_counter() - started,
                "trials": store.context.trials.trials,
                "label": decided.label,
                "stage": decided.stage,
                "noisy": store.aux.get("noisy_trials_aux"),
            }
            if name == "exhaustive":
                # The fine model's verdict on every grasp, as if there were no coarse stage.
                runs[name]["fine_all"] = model.fine_.accept_vectors(store.matrix())
        full, sequential, budgeted = (runs[name] for name in RUNS)
        truth = full["fine_all"]
        passed = sequential["stage"] == FINE
        filled = budgeted["stage"] == FINE
        noisy = sequential["noisy"][passed]
        rows.append(
            {
                "object": entry.object_id,
                "grasps": len(truth),
                "coarse_positives": int(passed.sum()),
                "positives_exhaustive": int(full["label"].sum()),
                "positives_sequential": int(sequential["label"].sum()),
                "fine_positives_without_coarse": int(truth.sum()),
                "coarse_recall": float(passed[truth].mean()) if truth.any() else None,
                "disagreements_all": int(np.sum(sequential["label"] != full["label"])),
                "disagreements_coarse_positives": int(
                    np.sum(sequential["label"][passed] != full["label"][passed])
                ),
                "noisy_trials_per_coarse_positive": float(noisy.mean()) if len(noisy) else None,
                "filled_in_job": int(filled.sum()),
                "positives_job": int(budgeted["label"].sum()),
                "job_labels_differing_from_exhaustive": int(
                    np.sum(budgeted["label"][filled] != full["label"][filled])
                ),
                **{
                    f"{key}_{name}": runs[name][key]
                    for name in RUNS
                    for key in ("seconds", "trials")
                },
            }
        )
    total = {
        key: sum(r[key] for r in rows)
        for key in (
            "grasps",
            "coarse_positives",
            "disagreements_all",
            "disagreements_coarse_positives",
            "filled_in_job",
            "job_labels_differing_from_exhaustive",
            *(f"{key}_{name}" for name in RUNS for key in ("seconds", "trials")),
        )
    }
    recalls = [r["coarse_recall"] for r in rows if r["coarse_recall"] is not None]
    truth_total = sum(r["fine_positives_without_coarse"] for r in rows)
    recalled = sum(
        r["coarse_recall"] * r["fine_positives_without_coarse"] for r in rows if r["coarse_recall"]
    )
    return {
        "benchmark": "lazy",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "command": f"gmd bench lazy --objects {n_objects} --first {first} --grid-step "
        f"{grid_step} --angles {n_angles} --fill-in-budget {fill_in_budget}",
        "evaluator": {"id": model.evaluator_id_, "content_hash": model.content_hash_},
        "objects": rows,
        "totals": total,
        "trials_ratio_sequential": total["trials_exhaustive"] / max(total["trials_sequential"], 1),
        "trials_ratio_job": total["trials_exhaustive"] / max(total["trials_job"], 1),
        "seconds_ratio_job": total["seconds_exhaustive"] / max(total["seconds_job"], 1e-9),
        "coarse_recall_pooled": recalled / truth_total if truth_total else None,
        "coarse_recall_per_object_min": min(recalls) if recalls else None,
        "label_agreement_all": 1 - total["disagreements_all"] / max(total["grasps"], 1),
        "label_agreement_coarse_positives": 1
        - total["disagreements_coarse_positives"] / max(total["coarse_positives"], 1),
    }
