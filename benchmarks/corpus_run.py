"""``gmd bench corpus``: a whole corpus as one job through the job store and a coordinator,
as an operator runs it, with its wall time, rate, failures, memory and size."""

from __future__ import annotations

import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import psutil
import pybullet_data

from gmd.benchmarks import machine
from gmd.benchmarks.pipeline import PAPER_CORPUS
from gmd.schema import open_dataset
from gmd.services.jobs import submit_job
from gmd.services.store import JobStore, sqlite_url
from gmd.workers.params import JobParams

SAMPLE_SECONDS = 5.0


def bench_corpus(
    count: int = 1000,
    workers: int = 2,
    out: str | None = None,
    params: JobParams | None = None,
    project_cores: int = 64,
) -> dict[str, Any]:
    """The first ``count`` of pybullet_data's ``random_urdfs`` as one job: ``gmd submit``'s
    store call, then ``gmd coordinator --once`` in a subprocess with ``workers`` workers and
    an empty preparation cache (a corpus's first run). The RSS of every Ray worker process
    is sampled every 5 s; the report has the wall time, objects per minute, failed objects
    with their reasons, peak memory per worker, the dataset's size on disk and the wall-time
    projection to the paper's 20,000 objects on ``project_cores`` cores (linear in cores).
    """
    params = params or JobParams()
    work = Path(tempfile.mkdtemp(prefix="gmd-bench-corpus-"))
    dataset = Path(out) if out else work / "dataset"
    url = sqlite_url(work / "jobs.db")
    store = JobStore(url)
    store.migrate()
    corpus = str(Path(pybullet_data.getDataPath()) / "random_urdfs")
    job_id = submit_job(store, corpus, str(dataset), params.with_options(limit=count))
    env = {**os.environ, "GMD_CACHE_DIR": str(work / "cache"), "RAY_AUTH_MODE": "disabled"}
    env.pop("RAY_ADDRESS", None)
    command = [sys.executable, "-m", "gmd.services.cli", "coordinator", "--once"]
    command += ["--db", url, "--workers", str(workers)]
    started = time.perf_counter()
    coordinator = subprocess.Popen(
        command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    peaks: dict[int, float] = {}
    stop = threading.Event()
    sampler = threading.Thread(target=_sample_workers, args=(coordinator.pid, peaks, stop))
    sampler.start()
    _, stderr = coordinator.communicate()
    wall = time.perf_counter() - started
    stop.set()
    sampler.join()
    if coordinator.returncode != 0:
        raise RuntimeError(f"the coordinator failed: {stderr.decode()[-3000:]}")
    job = store.job(job_id)
    objects = open_dataset(str(dataset)).objects().to_pylist()
    failed = [o for o in objects if o["status"] != "ok"]
    size = sum(f.stat().st_size for f in dataset.rglob("*") if f.is_file())
    rate = len(objects) / wall * 60
    per_core = rate / workers
    return {
        "benchmark": "corpus",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "command": f"gmd bench corpus --count {count} --workers {workers}",
        "job": {"state": job.state, "error": job.error, "objects_total": job.objects_total},
        "params": {
            "grid_step": params.sampling.grid_step,
            "angles": params.sampling.n_angles,
            "views": params.camera.n_views,
            "image_size": params.camera.width,
            "evaluator": params.spec.evaluator,
            "fill_in_budget": params.spec.fill_in_budget,
            "shard_size": params.spec.shard_size,
        },
        "wall_seconds": wall,
        "objects": len(objects),
        "objects_per_minute": rate,
        "failed": len(failed),
        "failures_by_reason": Counter(_reason(o["error"]) for o in failed),
        "failed_objects": [(o["object_id"], o["error"]) for o in failed],
        "cpu_seconds_per_object_median": _median(
            o["cpu_seconds"] for o in objects if o["cpu_seconds"]
        ),
        "positives": sum(o["n_positive"] or 0 for o in objects),
        "negatives": sum(o["n_negative"] or 0 for o in objects),
        "peak_rss_mb_per_worker": sorted(peaks.values(), reverse=True),
        "dataset_bytes": size,
        "dataset": str(dataset),
        "projection": {
            "objects": PAPER_CORPUS,
            "cores": project_cores,
            "hours": PAPER_CORPUS / (per_core * project_cores) / 60,
            "assumes": "this run's objects per minute per core, scaling linearly",
        },
    }


def _sample_workers(root: int, peaks: dict[int, float], stop: threading.Event) -> None:
    """The highest RSS (MB) seen of each Ray worker process under ``root``."""
    while not stop.wait(SAMPLE_SECONDS):
        try:
            children = psutil.Process(root).children(recursive=True)
        except psutil.NoSuchProcess:
            return
        for child in children:
            try:
                if child.cmdline()[:1] and child.cmdline()[0].startswith("ray::"):
                    rss = child.memory_info().rss / 2**20
                    peaks[child.pid] = max(peaks.get(child.pid, 0.0), rss)
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue


def _reason(error: str | None) -> str:
    """A failure's kind: its message up to the first colon."""
    return (error or "unknown").split(":", 1)[0][:80]


def _median(values) -> float | None:
    values = list(values)
    return statistics.median(values) if values else None
