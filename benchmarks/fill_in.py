"""``gmd bench fill-in``: where the fill-in budget goes, side by side on objects the shipped
evaluator never saw: positives an object keeps and what each costs, per strategy.

Every object runs once per strategy, the strategies of one object back to back in the same
worker process, so the machine's drift falls on all of them alike. A kept grasp is projected
into every view of its object, so an image shows its object's kept positives (those in
frame): positives per image are positives per object here. The judge's precision on the kept
positives is measured by ``gmd bench quality``, not here.
"""

from __future__ import annotations

import multiprocessing
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from gmd.benchmarks import children_cpu_seconds, machine
from gmd.evaluator.registry import cached_evaluator
from gmd.workers.corpus import random_objects
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.pipeline import process_object

STRATEGIES = ("even", "ranked")


def _strategies_task(entry, jobs: dict[str, dict], cache_dir: str) -> dict[str, dict]:
    """One object under each strategy's job, in this process: kept positives and CPU-s.
    The object is prepared first, untimed, so that no strategy pays for the cache."""
    prepare_entry(entry, JobParams.from_dict(next(iter(jobs.values()))), Path(cache_dir))
    out = {}
    for name, params_dict in jobs.items():
        params = JobParams.from_dict(params_dict)
        decider = cached_evaluator(params.spec.evaluator, None, params.gripper.friction)
        children_before, cpu_before = children_cpu_seconds(), time.process_time()
        result = process_object(entry, params, Path(cache_dir), decider)
        record = result.record
        out[name] = {
            "status": record.status,
            "error": record.error,
            "cpu_seconds": time.process_time()
            - cpu_before
            + children_cpu_seconds()
            - children_before,
            "positives": record.n_positive,
            "negatives": record.n_negative,
            "filled_in": record.n_filled_in,
            "unlabelled": record.n_unlabelled,
        }
    return out


def bench_fill_in(
    first: int = 100,
    count: int = 20,
    budget: int = 24,
    strategies: tuple[str, ...] = STRATEGIES,
    workers: int = 2,
    seed: int = 0,
    grid_step: float | None = None,
    angles: int | None = None,
    operating_point: str = "votes",
) -> dict[str, Any]:
    """random_urdfs ``first`` to ``first + count - 1`` under each fill-in strategy, at the
    job's defaults (the paper's density) unless ``grid_step`` / ``angles`` say otherwise,
    labelled at ``operating_point``."""
    options = {
        "fill_in_budget": budget,
        "seed": seed,
        "shard_size": 1,
        "operating_point": operating_point,
    }
    if grid_step:
        options["grid_step"] = grid_step
    if angles:
        options["angles"] = angles
    jobs = {name: JobParams.of(**options, fill_in=name).to_dict() for name in strategies}
    entries = random_objects(first, count)
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # no EGL or PyBullet state inherited
    with (
        tempfile.TemporaryDirectory(prefix="gmd-bench-cache-") as cache,
        ProcessPoolExecutor(workers, mp_context=context) as pool,
    ):
        rows = [
            f.result() for f in [pool.submit(_strategies_task, e, jobs, cache) for e in entries]
        ]
    wall = time.perf_counter() - started
    report: dict[str, Any] = {
        "benchmark": "fill-in",
        "machine": machine(),
        "objects": [e.object_id for e in entries],
        "budget": budget,
        "job": JobParams.from_dict(jobs[strategies[0]]).spec.model_dump(exclude={"fill_in"}),
        "wall_seconds": wall,
        "strategies": {},
    }
    for name in strategies:
        measured = [row[name] for row in rows]
        ok = [m for m in measured if m["status"] == "ok"]
        positives = np.array([m["positives"] for m in ok])
        cpu = np.array([m["cpu_seconds"] for m in ok])
        report["strategies"][name] = {
            "objects_ok": len(ok),
            "failed": [
                (e.object_id, m["error"])
                for e, m in zip(entries, measured, strict=True)
                if m["status"] != "ok"
            ],
            "positives_per_object": {
                "median": float(np.median(positives)) if len(ok) else None,
                "mean": float(positives.mean()) if len(ok) else None,
                "total": int(positives.sum()),
            },
            "objects_without_positive": int((positives == 0).sum()),
            "objects_with_at_least_5": int((positives >= 5).sum()),
            "cpu_seconds_per_object_median": statistics.median(cpu) if len(ok) else None,
            "cpu_seconds_per_positive": float(cpu.sum() / positives.sum())
            if positives.sum()
            else None,
            "filled_in_per_object_mean": float(np.mean([m["filled_in"] for m in ok])),
            "per_object": {
                e.object_id: m["positives"] for e, m in zip(entries, measured, strict=True)
            },
        }
    if len(strategies) == 2:
        a, b = (report["strategies"][s] for s in strategies)
        pa, pb = a["positives_per_object"]["total"], b["positives_per_object"]["total"]
        report[f"positives_{strategies[1]}_over_{strategies[0]}"] = pb / pa if pa else None
    return report
