"""``gmd bench pipeline``: what a job costs per object and per stage at the paper's density,
lazy against exhaustive, and what the paper's 20,000-object corpus would cost."""

from __future__ import annotations

import dataclasses
import datetime
import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from gmd.benchmarks import children_cpu_seconds, machine
from gmd.evaluator.registry import cached_evaluator
from gmd.schema.metrics import GROUP_SPECS
from gmd.workers.corpus import demo_corpus
from gmd.workers.job import JOB_DEFAULTS
from gmd.workers.params import JobParams
from gmd.workers.physics import world_for
from gmd.workers.pipeline import process_object, write_results
from gmd.workers.rendering import renderer_for

PAPER_CORPUS = 20_000  # objects in the paper's corpus (§4)
CPU_GOAL = 10.0  # CPU-seconds per object at the paper's density, default evaluator


def _pipeline_task(entry, params_dict: dict, cache_dir: str, dataset_root: str) -> dict:
    """One object in a fresh process: annotate it, write it as a shard, and measure."""

    params = JobParams.from_dict(params_dict)
    # What a worker does once, not per object: load the evaluator, open the EGL context,
    # build the physics world (each is cached per process, so only a first task pays).
    started = time.perf_counter()
    decider = cached_evaluator(params.spec.evaluator, None, params.gripper.friction)
    renderer_for(params.camera.width, params.camera.height)
    world_for(params.gripper)
    startup = time.perf_counter() - started
    children_before = children_cpu_seconds()
    cpu_before = time.process_time()
    result = process_object(entry, params, Path(cache_dir), decider)
    seconds = result.times.flat()
    started = time.perf_counter()
    if result.record.status == "ok":
        write_results(f"shard-{entry.object_id.replace('/', '_')}", [result], params, dataset_root)
    seconds["write"] = time.perf_counter() - started
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)  # for the sandbox's peak RSS
    children_cpu = children_cpu_seconds() - children_before
    row = result.record
    return {
        "object": entry.object_id,
        "status": row.status,
        "error": row.error,
        "cpu_seconds": time.process_time() - cpu_before + children_cpu,
        "sandbox_cpu_seconds": children_cpu,
        "wall_seconds": row.seconds + seconds["write"],
        "stage_seconds": seconds,
        "group_candidates": dict(result.group_candidates),
        "candidates": row.n_candidates,
        "grasps": row.n_unique,
        "trials": row.n_trials,
        "worker_pid": os.getpid(),
        "worker_startup_seconds": startup,
        "peak_rss_mb": own.ru_maxrss / 1024,
        "sandbox_peak_rss_mb": children.ru_maxrss / 1024,
    }


def bench_pipeline(
    n_objects: int = 5,
    workers: int = 2,
    cores: tuple[int, ...] = (2, 16, 64, 256),
    exhaustive: bool = False,
    grid_step: float | None = None,
    n_angles: int | None = None,
    seed: int = 0,
    baseline: int = 0,
) -> dict[str, Any]:
    """The cost of a job per object and per stage, at the paper's density by default.

    ``baseline`` objects (the first ones) also run with the full protocol of before issue
    19, side by side in the same pool: every coarse positive filled in (no budget) and all
    five noisy trials for each.

        The first ``n_objects`` demo objects run in ``workers`` worker processes with an empty
        preparation cache, as a job's first sight of an object does: load
        and prepare (sandboxed), sample, contacts, centre, the evaluator with every metric
        group it asks for, balance, render, project, and writing the object as a shard. CPU
        seconds include the sandbox's children; stage shares are of wall time in the worker,
        which is single-threaded. A worker's one-off start (evaluator, EGL context, physics world)
    is reported apart; its peak memory is the most its process held over its objects.
    ``exhaustive`` also runs every object with all 36 metrics for
        every grasp; otherwise exhaustive cost is estimated from this run's cost per candidate
        of each group. The projection to the paper's corpus divides the mean CPU-seconds per
        object by the cores, assuming perfect scaling (``gmd bench service`` measures it).
    """
    params = JobParams.of(
        grid_step=grid_step or JOB_DEFAULTS.grid_step,
        angles=n_angles or JOB_DEFAULTS.angles,
        seed=seed,
        shard_size=1,
    )
    sampling = params.sampling
    runs = {"lazy": params}
    if baseline:
        runs["full_protocol"] = dataclasses.replace(
            params.with_options(fill_in_budget=0), sequential_trials=False
        )
    if exhaustive:
        runs["exhaustive"] = params.with_options(exhaustive=True)
    entries = demo_corpus()[:n_objects]
    measured: dict[str, list[dict]] = {}
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # no EGL or PyBullet state inherited
    for name, job in runs.items():
        with (
            tempfile.TemporaryDirectory(prefix="gmd-bench-cache-") as cache,
            tempfile.TemporaryDirectory(prefix="gmd-bench-out-") as out,
            ProcessPoolExecutor(workers, mp_context=context) as pool,
        ):
            chosen = entries[:baseline] if name == "full_protocol" else entries
            futures = [pool.submit(_pipeline_task, e, job.to_dict(), cache, out) for e in chosen]
            measured[name] = [f.result() for f in futures]
    failed = [r for rows in measured.values() for r in rows if r["status"] != "ok"]
    if failed:
        raise RuntimeError(f"objects failed: {[(r['object'], r['error']) for r in failed]}")
    lazy = measured["lazy"]

    def spread(values) -> dict[str, float]:
        values = list(values)
        return {
            "median": statistics.median(values),
            "min": min(values),
            "max": max(values),
            "mean": statistics.fmean(values),
        }

    totals: dict[str, float] = {}
    for row in lazy:
        for stage, value in row["stage_seconds"].items():
            totals[stage] = totals.get(stage, 0.0) + value
    wall = sum(r["wall_seconds"] for r in lazy)
    totals["other"] = max(0.0, wall - sum(totals.values()))
    shares = {k: v / wall for k, v in sorted(totals.items(), key=lambda kv: -kv[1])}
    cpu = spread(r["cpu_seconds"] for r in lazy)
    projection = {
        str(n): {
            "hours": PAPER_CORPUS * cpu["mean"] / n / 3600,
            "core_hours": PAPER_CORPUS * cpu["mean"] / 3600,
        }
        for n in cores
    }
    report = {
        "benchmark": "pipeline",
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "objects": [e.object_id for e in entries],
        "workers": workers,
        "density": {"grid_step": sampling.grid_step, "n_angles": sampling.n_angles},
        "camera": {"views": params.camera.n_views, "size": params.camera.width},
        "evaluator": params.spec.evaluator,
        "fill_in_budget": params.spec.fill_in_budget,
        "sequential_trials": params.sequential_trials,
        "cpu_seconds_per_object": cpu,
        "goal_cpu_seconds_per_object": CPU_GOAL,
        "goal_met": cpu["median"] <= CPU_GOAL and len(lazy) >= 10,
        "full_protocol": _baseline_figures(lazy, measured.get("full_protocol")),
        "wall_seconds_per_object": spread(r["wall_seconds"] for r in lazy),
        "stage_share": shares,
        "stage_seconds_per_object": {k: v / len(lazy) for k, v in totals.items()},
        "trials_per_object": spread(r["trials"] for r in lazy),
        "grasps_per_object": spread(r["grasps"] for r in lazy),
        "peak_rss_mb_per_worker": _per_worker_peaks(lazy),
        "worker_startup_seconds": spread(
            r["worker_startup_seconds"] for r in lazy if r["worker_startup_seconds"] > 0.05
        ),
        "sandbox_peak_rss_mb": spread(r["sandbox_peak_rss_mb"] for r in lazy),
        "exhaustive": _exhaustive_figures(lazy, measured.get("exhaustive"), params),
        "projection_paper_corpus": {"objects": PAPER_CORPUS, "cores": projection},
        "per_object": lazy,
        "seconds": time.perf_counter() - started,
    }
    if "exhaustive" in measured:
        report["per_object_exhaustive"] = measured["exhaustive"]
    return report


def _baseline_figures(lazy: list[dict], full: list[dict] | None) -> dict | None:
    """The same objects with the full protocol: CPU-seconds and trials, and the ratios."""
    if not full:
        return None
    pairs = [(row, lazy[k]) for k, row in enumerate(full)]
    return {
        "objects": [row["object"] for row, _ in pairs],
        "cpu_seconds_per_object": statistics.median(row["cpu_seconds"] for row, _ in pairs),
        "trials_per_object": statistics.median(row["trials"] for row, _ in pairs),
        "cpu_ratio_median": statistics.median(
            row["cpu_seconds"] / job["cpu_seconds"] for row, job in pairs
        ),
        "trial_ratio_median": statistics.median(
            row["trials"] / max(job["trials"], 1) for row, job in pairs
        ),
        "per_object": full,
    }


def _per_worker_peaks(rows: list[dict]) -> dict[str, float]:
    peaks: dict[int, float] = {}
    for row in rows:
        peaks[row["worker_pid"]] = max(peaks.get(row["worker_pid"], 0.0), row["peak_rss_mb"])
    return {"max": max(peaks.values()), "per_worker": sorted(peaks.values())}


def _exhaustive_figures(lazy: list[dict], exhaustive: list[dict] | None, params) -> dict:
    """Lazy against exhaustive: measured when the exhaustive run was made, else estimated.

    The estimate charges every grasp every group at the cost per candidate this lazy run
    measured for it (the shake sequence runs the nominal trial on the way, so ``trial`` is
    not charged again), and keeps the lazy run's other stages.
    """
    per_candidate: dict[str, list[float]] = {}
    for row in lazy:
        for group, count in row["group_candidates"].items():
            if count and group in row["stage_seconds"]:
                per_candidate.setdefault(group, []).append(row["stage_seconds"][group] / count)
    cost = {g: float(np.median(v)) for g, v in per_candidate.items()}
    rows = []
    for k, row in enumerate(lazy):
        groups_lazy = sum(row["stage_seconds"].get(g, 0.0) for g in GROUP_SPECS)
        estimate = row["cpu_seconds"] - groups_lazy
        estimate += sum(cost.get(g, 0.0) * row["grasps"] for g in GROUP_SPECS if g != "trial")
        entry = {
            "object": row["object"],
            "lazy_cpu_seconds": row["cpu_seconds"],
            "lazy_trials": row["trials"],
            "exhaustive_trials": row["grasps"] * (1 + params.metric_params.robust_trials),
            "exhaustive_cpu_seconds_estimated": estimate,
        }
        if exhaustive is not None:
            entry["exhaustive_cpu_seconds"] = exhaustive[k]["cpu_seconds"]
            entry["exhaustive_trials"] = exhaustive[k]["trials"]
        rows.append(entry)
    key = "exhaustive_cpu_seconds" if exhaustive is not None else "exhaustive_cpu_seconds_estimated"
    return {
        "measured": exhaustive is not None,
        "group_cost_per_candidate_s": cost,
        "objects": rows,
        "cpu_ratio_median": float(np.median([r[key] / r["lazy_cpu_seconds"] for r in rows])),
        "trial_ratio_median": float(
            np.median([r["exhaustive_trials"] / max(r["lazy_trials"], 1) for r in rows])
        ),
    }
