"""``gmd bench service``'s API latency: a served API answering under an open-loop load while a
job runs."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from gmd.services.jobs import submit_job
from gmd.services.store import JobStore, sqlite_url
from gmd.workers.params import JobParams


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def api_latency(work: Path, env: dict[str, str], gmd: list[str], seconds: float) -> dict[str, Any]:
    """Latency of ``GET /v1/jobs/{id}`` at 100 requests a second for ``seconds``, while a
    coordinator runs a demo job: the API must stay responsive under a running job."""
    url = sqlite_url(work / "jobs.db")
    store = JobStore(url)
    store.migrate()
    job_id = submit_job(store, "demo", str(work / "served"), JobParams.of(shard_size=1, limit=4))
    port = free_port()
    env = {**env, "GMD_DATABASE_URL": url, "GMD_API__DEV_MODE": "1"}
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
