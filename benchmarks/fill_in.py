"""``gmd bench fill-in``: where the fill-in budget goes and which operating point labels, side
by side on objects the shipped evaluator never saw: positives an object keeps, what each
costs, and how many of them the independent judge confirms.

A configuration is ``FILL_IN[:OPERATING_POINT[:BUDGET]]`` (``ranked:training:96``); the parts
left out are the run's ``operating_point`` and ``budget``. Every object runs once per
configuration, back to back in the same worker process, so the machine's drift falls on all
of them alike. A kept grasp is projected into every view of its object, so an image shows
its object's kept positives (those in frame): positives per image are positives per object.

With ``judge_sample`` the MuJoCo judge attempts up to that many of each object's kept
positives and as many kept negatives per configuration (seeded, the judge's own 20 noisy
attempts, positive at 80 %), outside the timed work: the confirmed positives are estimated
per object as its positives times the share of its judged ones the judge accepts.

With ``judge_probe`` the judge also attempts that many of each object's coarse positives
(the candidates the cheap screen passes, drawn evenly, seeded), whatever any configuration
keeps: an object where it accepts one, or accepts a kept positive of any configuration, is
one "where the judge finds a positive", the objects issue 31's density goals count.
"""

from __future__ import annotations

import multiprocessing
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, get_args

import numpy as np

from gmd.benchmarks import children_cpu_seconds, machine
from gmd.benchmarks.quality_labels import judge_sampled_grasps
from gmd.benchmarks.quality_stats import wilson_interval
from gmd.evaluator.decision import COARSE
from gmd.evaluator.fine import OPERATING_POINTS
from gmd.evaluator.registry import cached_evaluator
from gmd.schema.conventions import wrap_angle
from gmd.workers.corpus import random_objects
from gmd.workers.job import FillInName
from gmd.workers.judge import JudgeParams
from gmd.workers.objects import object_metrics, object_rng, prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.pipeline import label_grasps, process_object

# The job spec's choices, not copies of them.
STRATEGIES = get_args(FillInName)


def parse_config(text: str, operating_point: str, budget: int) -> dict[str, Any]:
    """``FILL_IN[:OPERATING_POINT[:BUDGET]]`` as job options, the run's for what is left out.

    Raises
    ------
    ValueError
        naming the part that is not a strategy, an operating point or a budget.
    """
    parts = text.split(":")
    if not 1 <= len(parts) <= 3 or parts[0] not in STRATEGIES:
        raise ValueError(
            f"configuration {text!r}: FILL_IN[:POINT[:BUDGET]], FILL_IN one of "
            f"{', '.join(STRATEGIES)}"
        )
    point = parts[1] if len(parts) > 1 else operating_point
    if point not in OPERATING_POINTS:
        raise ValueError(
            f"configuration {text!r}: the point is one of {', '.join(OPERATING_POINTS)}"
        )
    try:
        spent = int(parts[2]) if len(parts) > 2 else budget
    except ValueError:
        raise ValueError(f"configuration {text!r}: the budget is an integer") from None
    if spent < 1:
        raise ValueError(f"configuration {text!r}: the budget is at least 1")
    return {"fill_in": parts[0], "operating_point": point, "fill_in_budget": spent}


def _configs_task(
    entry, jobs: dict[str, dict], cache_dir: str, judge_sample: int, seed: int, probe: int = 0
) -> dict[str, dict]:
    """One object under each configuration's job, in this process: kept positives, CPU-s,
    and the judge's verdicts on a sample of them. The object is prepared first, untimed, so
    that no configuration pays for the cache; an object that cannot be prepared (a broken
    mesh) fails alone, with its reason, as a job's object does."""
    first = JobParams.from_dict(next(iter(jobs.values())))
    try:
        prepare_entry(entry, first, Path(cache_dir))
    except Exception as error:  # the object's own failure, reported with the others
        failed = {
            "object_id": entry.object_id,
            "status": "failed",
            "error": f"{type(error).__name__}: {error}",
        }
        return {name: dict(failed) for name in jobs}
    out = {}
    for name, params_dict in jobs.items():
        params = JobParams.from_dict(params_dict)
        decider = cached_evaluator(params.spec.evaluator, None, params.gripper.friction)
        children_before, cpu_before = children_cpu_seconds(), time.process_time()
        result = process_object(entry, params, Path(cache_dir), decider)
        cpu = time.process_time() - cpu_before + children_cpu_seconds() - children_before
        record = result.record
        out[name] = {
            "object_id": entry.object_id,
            "status": record.status,
            "error": record.error,
            "cpu_seconds": cpu,
            "positives": record.n_positive,
            "negatives": record.n_negative,
            "filled_in": record.n_filled_in,
            "unlabelled": record.n_unlabelled,
        }
        if judge_sample and record.status == "ok":
            try:
                judged = _judged(entry, params, result.grasps, cache_dir, judge_sample, seed)
            except Exception as error:  # the judge cannot build this object: none judged
                judged = {"judge_error": f"{type(error).__name__}: {error}"}
            out[name].update(judged)
    if probe:
        try:
            probed = _probe(entry, first, cache_dir, probe, seed)
        except Exception as error:  # as for the judged samples: this object probes nothing
            probed = {"probe_error": f"{type(error).__name__}: {error}"}
        for row in out.values():
            row.update(probed)
    return out


def _probe(entry, params: JobParams, cache_dir: str, probe: int, seed: int) -> dict[str, Any]:
    """The judge's verdicts on up to ``probe`` of one object's coarse positives, drawn evenly
    (untimed: the question is whether the object has positives the judge confirms at all)."""
    found = object_metrics(entry, params, Path(cache_dir))
    decider = cached_evaluator(params.spec.evaluator, None, params.gripper.friction)
    passed = np.flatnonzero(label_grasps(found.store, params, decider).stage != COARSE)
    rng = object_rng(seed, f"fill-in-probe:{entry.object_id}")
    chosen = np.sort(rng.choice(passed, min(probe, len(passed)), replace=False))
    candidates = found.candidates
    poses = np.column_stack([candidates.centers[chosen], wrap_angle(candidates.phis[chosen])])
    judge = JudgeParams()
    rates = (
        judge_sampled_grasps(entry, params, judge, cache_dir, poses, seed)
        if len(chosen)
        else np.zeros(0)
    )
    return {
        "coarse_positives": int(len(passed)),
        "probe_judged": int(len(chosen)),
        "probe_accepts": int(np.sum(rates >= judge.success_threshold)),
    }


def _judged(entry, params, grasps, cache_dir, sample, seed) -> dict[str, Any]:
    """The judge's verdicts on up to ``sample`` kept positives and negatives of one object."""
    once = grasps["image_id"] == 0  # every kept grasp once (it is in every view)
    poses = np.column_stack([grasps[k][once] for k in ("x", "y", "z", "phi")])
    labels = grasps["label"][once]
    rng = object_rng(seed, f"fill-in-judged:{entry.object_id}")
    judge = JudgeParams()
    verdicts: dict[str, Any] = {}
    for kind, label in (("positives", 1), ("negatives", 0)):
        members = np.flatnonzero(labels == label)
        chosen = np.sort(rng.choice(members, min(sample, len(members)), replace=False))
        started = time.process_time()
        rates = (
            judge_sampled_grasps(entry, params, judge, cache_dir, poses[chosen], seed)
            if len(chosen)
            else np.zeros(0)
        )
        verdicts[f"judged_{kind}"] = int(len(chosen))
        verdicts[f"judge_accepts_{kind}"] = int(np.sum(rates >= judge.success_threshold))
        verdicts[f"judge_cpu_seconds_{kind}"] = time.process_time() - started
    return verdicts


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
    judge_sample: int = 0,
    judge_probe: int = 0,
) -> dict[str, Any]:
    """random_urdfs ``first`` to ``first + count - 1`` under each configuration
    (``strategies``, module docstring), at the job's defaults (the paper's density) unless
    ``grid_step`` / ``angles`` say otherwise."""
    options: dict[str, Any] = {"seed": seed, "shard_size": 1}
    if grid_step:
        options["grid_step"] = grid_step
    if angles:
        options["angles"] = angles
    configs = {name: parse_config(name, operating_point, budget) for name in strategies}
    jobs = {name: JobParams.of(**options, **config).to_dict() for name, config in configs.items()}
    entries = random_objects(first, count)
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # no EGL or PyBullet state inherited
    with (
        tempfile.TemporaryDirectory(prefix="gmd-bench-cache-") as cache,
        ProcessPoolExecutor(workers, mp_context=context) as pool,
    ):
        futures = [
            pool.submit(_configs_task, e, jobs, cache, judge_sample, seed, judge_probe)
            for e in entries
        ]
        rows = [f.result() for f in futures]
    # Objects where the judge accepts a grasp: a probed coarse positive or any kept positive.
    found = {
        m["object_id"]
        for row in rows
        for m in row.values()
        if m.get("probe_accepts", 0) or m.get("judge_accepts_positives", 0)
    }
    report: dict[str, Any] = {
        "benchmark": "fill-in",
        "machine": machine(),
        "objects": [e.object_id for e in entries],
        "job": JobParams.from_dict(next(iter(jobs.values()))).spec.model_dump(
            exclude={"fill_in", "operating_point", "fill_in_budget"}
        ),
        "judge_sample": judge_sample,
        "judge_probe": judge_probe,
        "wall_seconds": time.perf_counter() - started,
        "strategies": {
            name: _summary(config, entries, [row[name] for row in rows], judge_sample, found)
            for name, config in configs.items()
        },
    }
    if judge_probe:
        probed = [row[next(iter(configs))] for row in rows]
        report["probe"] = {
            "objects_probed": sum("probe_judged" in m for m in probed),
            "objects_where_the_judge_finds_a_positive": len(found),
            "probe_accepts_share": _share(
                sum(m.get("probe_accepts", 0) for m in probed),
                sum(m.get("probe_judged", 0) for m in probed),
            ),
            "errors": {m["object_id"]: m["probe_error"] for m in probed if "probe_error" in m},
        }
    if len(strategies) == 2:
        a, b = (report["strategies"][s]["positives_per_object"]["total"] for s in strategies)
        report[f"positives_{strategies[1]}_over_{strategies[0]}"] = b / a if a else None
    return report


def _share(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def _summary(config, entries, measured, judge_sample, found: set[str]) -> dict[str, Any]:
    ok = [m for m in measured if m["status"] == "ok"]
    positives = np.array([m["positives"] for m in ok], np.int64)
    cpu = np.array([m["cpu_seconds"] for m in ok])
    summary: dict[str, Any] = {
        **config,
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
        "cpu_seconds_per_positive": float(cpu.sum() / positives.sum()) if positives.sum() else None,
        "filled_in_per_object_mean": float(np.mean([m["filled_in"] for m in ok])) if ok else None,
        "per_object": {m["object_id"]: m["positives"] for m in ok},
    }
    if judge_sample:
        summary["judge"] = _judge_summary(ok, cpu)
    if found:
        summary["where_the_judge_finds_a_positive"] = _density(
            [m for m in ok if m["object_id"] in found]
        )
    return summary


def _density(measured: list[dict]) -> dict[str, Any]:
    """Issue 31's density figures over the objects where the judge finds a positive: kept
    positives an object (each in every view, so an image's too) and the confirmed estimate."""
    positives = np.array([m["positives"] for m in measured], np.int64)
    confirmed = [_confirmed(m) for m in measured]
    return {
        "objects": len(measured),
        "positives_per_object_median": float(np.median(positives)),
        "objects_without_positive": int((positives == 0).sum()),
        "objects_with_at_least_5": int((positives >= 5).sum()),
        "confirmed_per_object_median": float(np.median(confirmed)),
        "objects_without_confirmed_positive": int(sum(c == 0 for c in confirmed)),
    }


def _confirmed(measured: dict) -> float:
    """One object's confirmed positives, estimated: its kept positives times the share of
    its judged ones the judge accepts (none judged, as where it kept none or the judge could
    not build it: none confirmed)."""
    judged = measured.get("judged_positives", 0)
    return measured["positives"] * measured["judge_accepts_positives"] / judged if judged else 0.0


def _judge_summary(measured: list[dict], cpu: np.ndarray) -> dict[str, Any]:
    """The judge's precision on the kept positives (pooled over the judged ones, with its
    95 % Wilson interval), its rejection of kept negatives, and the confirmed positives
    estimated object by object (an object the judge could not build counts none)."""
    ok = [m for m in measured if "judge_error" not in m]
    judged = sum(m["judged_positives"] for m in ok)
    accepted = sum(m["judge_accepts_positives"] for m in ok)
    judged_negatives = sum(m["judged_negatives"] for m in ok)
    rejected = judged_negatives - sum(m["judge_accepts_negatives"] for m in ok)
    per_object = [_confirmed(m) for m in ok]
    confirmed = float(sum(per_object))
    return {
        "judged_positives": judged,
        "precision": accepted / judged if judged else None,
        "precision_interval": wilson_interval(accepted, judged) if judged else None,
        "judged_negatives": judged_negatives,
        "negatives_rejected": rejected / judged_negatives if judged_negatives else None,
        "confirmed_positives_estimate": confirmed,
        "objects_with_a_confirmed_positive": int(sum(m["judge_accepts_positives"] > 0 for m in ok)),
        "confirmed_per_object_median": float(np.median(per_object)) if ok else None,
        "cpu_seconds_per_confirmed_positive": float(cpu.sum() / confirmed) if confirmed else None,
        "judge_cpu_seconds": sum(
            m["judge_cpu_seconds_positives"] + m["judge_cpu_seconds_negatives"] for m in ok
        ),
        "judge_errors": {m["object_id"]: m["judge_error"] for m in measured if "judge_error" in m},
    }
