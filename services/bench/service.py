"""``gmd bench service``: the factory's own costs: throughput with one and two workers, the
share of worker time outside objects, and API latency under load."""

from __future__ import annotations

import asyncio
import datetime
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pybullet_data

from gmd.schema import open_dataset
from gmd.services.bench import machine
from gmd.services.coordinator import submit_job
from gmd.services.store import JobStore, sqlite_url
from gmd.workers.corpus import discover_corpus
from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import load_mesh
from gmd.workers.pipeline import JobParams
from gmd.workers.preparation import prepare_object

SPEEDUP_GOAL, OVERHEAD_GOAL, GOAL_OBJECTS = 1.8, 0.05, 20


def bench_service(
    n_objects: int = 24,
    grid_step: float = 0.005,
    n_angles: int = 20,
    seconds: float = 10.0,
    shard_size: int = 1,
) -> dict[str, Any]:
    """The factory's own costs, on this machine, in one run.

    1. Throughput: the same job, the first ``n_objects`` of pybullet_data's random_urdfs at
       the paper's density by default, with 1 and then 2 local workers (``gmd run`` in a
       fresh process each, the preparation cache warmed first so both see the same).
    2. Overhead: the share of worker time not spent inside objects, from the 2-worker run,
       split into Ray's start (every worker waits for it), the shard tasks' writing, and
       the time between tasks (a worker's first import of the pipeline, scheduling, the
       idle tail after a worker's last shard).
    3. API latency: ``gmd serve`` on localhost answering ``GET /v1/jobs/{id}`` at 100
       requests per second for ``seconds`` while a coordinator runs a job.
    """
    work = Path(tempfile.mkdtemp(prefix="gmd-bench-service-"))
    cache = work / "cache"
    env = {**os.environ, "GMD_CACHE_DIR": str(cache), "RAY_AUTH_MODE": "disabled"}
    corpus = Path(pybullet_data.getDataPath()) / "random_urdfs"
    for entry in discover_corpus(corpus)[:n_objects]:  # warm the cache: runs skip preparing
        prepare_object(load_mesh(entry.path), GripperSpec(), cache_dir=cache / "prepared")
    gmd = [sys.executable, "-m", "gmd.services.cli"]
    job = [
        str(corpus),
        "--limit",
        str(n_objects),
        "--grid-step",
        str(grid_step),
        "--angles",
        str(n_angles),
        "--views",
        "2",
        "--image-size",
        "200",
        "--shard-size",
        str(shard_size),
    ]
    runs = {}
    for workers in (1, 2):
        out = work / f"workers-{workers}"
        started = time.perf_counter()
        done = subprocess.run(
            [*gmd, "run", *job, "--workers", str(workers), "--out", str(out), "--no-progress"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        wall = time.perf_counter() - started
        summary = json.loads(done.stdout[done.stdout.index("{") :])
        object_seconds = sum(open_dataset(str(out)).objects().column("seconds").to_pylist())
        worker_seconds = workers * summary["seconds"]
        ray_start = workers * summary["ray_start_seconds"]  # every worker waits for Ray
        shard_writing = summary["task_seconds"] - object_seconds
        runs[workers] = {
            "wall_seconds": wall,
            "job_seconds": summary["seconds"],
            "objects_per_minute": n_objects / summary["seconds"] * 60,
            "object_seconds": object_seconds,
            "overhead_share": 1 - object_seconds / worker_seconds,
            # Where the worker time outside objects went, as shares of all worker time.
            "outside_objects": {
                "ray_start": ray_start / worker_seconds,
                "shard_writing": shard_writing / worker_seconds,
                "between_tasks": 1 - (ray_start + summary["task_seconds"]) / worker_seconds,
            },
        }

    speedup = runs[2]["objects_per_minute"] / runs[1]["objects_per_minute"]
    latency = _api_latency(work, env, gmd, seconds)
    return {
        "benchmark": "service",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "command": f"gmd bench service --objects {n_objects} --grid-step {grid_step} "
        f"--angles {n_angles} --shard-size {shard_size}",
        "throughput": {str(k): v for k, v in runs.items()},
        "speedup_2_over_1": speedup,
        "goals": {
            "speedup_at_least": SPEEDUP_GOAL,
            "overhead_below": OVERHEAD_GOAL,
            "objects_at_least": GOAL_OBJECTS,
            "met": speedup >= SPEEDUP_GOAL
            and runs[2]["overhead_share"] < OVERHEAD_GOAL
            and n_objects >= GOAL_OBJECTS,
        },
        "api_latency": latency,
    }


def _api_latency(work: Path, env: dict[str, str], gmd: list[str], seconds: float) -> dict[str, Any]:
    url = sqlite_url(work / "jobs.db")
    store = JobStore(url)
    store.migrate()
    job_id = submit_job(store, "demo", str(work / "served"), JobParams(shard_size=1), limit=4)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**env, "GMD_DATABASE_URL": url, "GMD_API__DEV_MODE": "1", "GMD_DATA_ROOT": str(work)}
    coordinator = subprocess.Popen(
        [*gmd, "coordinator", "--once", "--workers", "1"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    server = subprocess.Popen(
        [*gmd, "serve", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        while store.job(job_id).state == "queued":
            time.sleep(0.2)

        async def load() -> list[float]:
            latencies: list[float] = []
            async with httpx.AsyncClient(base_url=base, timeout=5) as client:

                async def one() -> None:
                    started = time.perf_counter()
                    response = await client.get(f"/v1/jobs/{job_id}")
                    response.raise_for_status()
                    latencies.append(time.perf_counter() - started)

                tasks = []
                start = time.perf_counter()
                for i in range(int(100 * seconds)):  # open loop: one request every 10 ms
                    await asyncio.sleep(max(0.0, start + i / 100 - time.perf_counter()))
                    tasks.append(asyncio.create_task(one()))
                await asyncio.gather(*tasks)
            return latencies

        latencies = np.array(asyncio.run(load())) * 1000
        running = store.job(job_id).state == "running"
    finally:
        server.terminate()
        server.wait(timeout=30)
        coordinator.terminate()
        coordinator.wait(timeout=60)
    return {
        "requests": len(latencies),
        "rate_per_s": 100,
        "p50_ms": float(np.percentile(latencies, 50)),
        "p99_ms": float(np.percentile(latencies, 99)),
        "max_ms": float(latencies.max()),
        "job_running_throughout": running,
    }
