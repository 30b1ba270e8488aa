"""``gmd bench service``: the factory's own costs: throughput with one and two workers, as
deployed (a running cluster and coordinator) and as ``gmd run``, the share of worker time
outside objects, and API latency under load."""

from __future__ import annotations

import datetime
import json
import multiprocessing
import os
import queue
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pybullet_data

from gmd.benchmarks import children_cpu_seconds, machine
from gmd.benchmarks.service_latency import api_latency, free_port
from gmd.evaluator.registry import cached_evaluator
from gmd.schema import open_dataset
from gmd.services.raytasks import LOCAL_OBJECT_STORE_BYTES
from gmd.services.store import JobStore, sqlite_url
from gmd.workers.corpus import CorpusEntry, discover_corpus
from gmd.workers.gripper import GripperSpec
from gmd.workers.meshes import load_mesh
from gmd.workers.params import JobParams
from gmd.workers.pipeline import process_object
from gmd.workers.preparation import prepare_object

SPEEDUP_GOAL, OVERHEAD_GOAL, GOAL_OBJECTS = 1.8, 0.05, 20
# The speedup goal as a share of what the machine allows: 1.8x of an ideal 2x. Where two
# plain processes side by side reach less than 2x (a shared VM's cores slow each other),
# 1.8x can be out of any factory's reach; this is the goal's closest real form there.
CEILING_SHARE_GOAL = SPEEDUP_GOAL / 2
VIEWS, IMAGE_SIZE = 2, 200  # the benchmark job's images (the factory's cost, not the paper's)
# The objects each process of the machine's ceiling works through, after one to warm up:
# about 4 s at the benchmark's density, long enough to outlast a scheduler's quantum.
CEILING_OBJECTS = 4
CEILING_TIMEOUT_S = 900
# How a job meets Ray. "service": the deployed factory, a Ray cluster up before jobs come and
# a long-running coordinator; its first job after it starts, and the next one (the steady
# state, its workers warm). "one-shot": `gmd run`, which starts a Ray of its own per job.
MODES = ("service", "one-shot")


def bench_service(
    n_objects: int = 24,
    grid_step: float = 0.005,
    n_angles: int = 20,
    seconds: float = 10.0,
    shard_size: int = 4,
    modes: tuple[str, ...] = MODES,
    rounds: int = 1,
    ceiling_rounds: int = 3,
) -> dict[str, Any]:
    """The factory's own costs, on this machine, in one run.

    1. Throughput: the same job, the first ``n_objects`` of pybullet_data's random_urdfs at
       the paper's density by default, with 1 and then 2 workers, in each of ``modes``
       (``MODES``), the preparation cache warmed first so every run sees the same. The
       service: ``ray start --head`` with that many CPUs, two jobs queued with ``gmd
       submit``, one ``gmd coordinator --once`` that joins the cluster and runs both. The
       one-shot: ``gmd run`` in a fresh process.
    2. Overhead: the share of worker time (workers x the job's wall time; for the service
       from the store's start to its finish of the job) not spent inside objects, split
       into the job's setup before its first task (the service's record of the job, its
       evaluator checked, the dataset created), starting or joining Ray (every worker waits
       for it), the shard tasks' writing, and the time between tasks (a worker's start and
       import of the pipeline, scheduling, the idle tail after a worker's last shard).
    3. The machine's ceiling (``machine_ceiling``), before the first job and after the last,
       ``ceiling_rounds`` rounds each (0: not measured): how much faster two processes doing
       the job's own object work side by side, with no Ray and no factory around them, get
       through it than one alone. A shared or virtual machine whose cores slow each other
       gives less than 2, and no factory gives more. The goal is judged both as written
       (``goals.met``) and against this ceiling (``goals.against_ceiling``: the speedup at
       least ``CEILING_SHARE_GOAL`` of it, the overhead as written).
    4. API latency: ``gmd serve`` on localhost answering ``GET /v1/jobs/{id}`` at 100
       requests per second for ``seconds`` while a coordinator runs a job.

    The goals are judged on the service's next job; the first job and the one-shot runner
    are judged beside it. With ``rounds`` above 1 every worker count runs that many times,
    in the order ``worker_order`` gives (1, 2, 2, 1, ...), and each count's runs are pooled
    (``pooled``): the machine's speed drifts over minutes, and a drift then falls on both
    counts alike instead of on the speedup.
    """
    unknown = set(modes) - set(MODES)
    if unknown or not modes:
        raise ValueError(f"modes are some of {MODES}, got {sorted(modes)}")
    if rounds < 1:
        raise ValueError(f"rounds is a count of runs of each worker count, got {rounds}")
    if ceiling_rounds < 0:
        raise ValueError(f"ceiling_rounds is a count of rounds (0: none), got {ceiling_rounds}")
    work = Path(tempfile.mkdtemp(prefix="gmd-bench-service-"))
    cache = work / "cache"
    env = {
        **{k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"},
        "GMD_CACHE_DIR": str(cache),
        "GMD_DATA_ROOT": str(work),
        "RAY_AUTH_MODE": "disabled",
    }
    corpus = Path(pybullet_data.getDataPath()) / "random_urdfs"
    entries = discover_corpus(corpus)[:n_objects]
    warm_cache(entries, cache)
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
        str(VIEWS),
        "--image-size",
        str(IMAGE_SIZE),
        "--shard-size",
        str(shard_size),
    ]
    params = JobParams.of(  # the job's, for the ceiling's plain processes
        grid_step=grid_step,
        angles=n_angles,
        views=VIEWS,
        image_size=IMAGE_SIZE,
        shard_size=shard_size,
    )
    sample = entries[:CEILING_OBJECTS]
    try:
        ceiling = [machine_ceiling(sample, params, cache, ceiling_rounds)] if ceiling_rounds else []
        legs: dict[str, dict[str, list[dict[str, Any]]]] = {}
        for leg, workers in enumerate(worker_order(rounds)):
            if "service" in modes:
                first, after = _service_jobs(
                    work / f"service-{workers}-{leg}", env, gmd, job, workers
                )
                legs.setdefault("service_first_job", {}).setdefault(str(workers), []).append(first)
                legs.setdefault("service_next_job", {}).setdefault(str(workers), []).append(after)
            if "one-shot" in modes:
                legs.setdefault("one_shot", {}).setdefault(str(workers), []).append(
                    _one_shot_job(work / f"one-shot-{workers}-{leg}", env, gmd, job, workers)
                )
        if ceiling_rounds:
            ceiling.append(machine_ceiling(sample, params, cache, ceiling_rounds))
        latency = api_latency(work, env, gmd, seconds)
    finally:  # the datasets were only measured: nobody reads them afterwards
        shutil.rmtree(work, ignore_errors=True)
    throughput = {
        name: {workers: pooled(runs) for workers, runs in by_workers.items()}
        for name, by_workers in legs.items()
    }
    speedup = {
        name: runs["2"]["objects_per_minute"] / runs["1"]["objects_per_minute"]
        for name, runs in throughput.items()
    }
    side_by_side = pooled_ceiling(ceiling) if ceiling else None
    of_ceiling = (
        None
        if side_by_side is None
        else {name: value / side_by_side["speedup"] for name, value in speedup.items()}
    )
    return {
        "benchmark": "service",
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "command": f"gmd bench service --objects {n_objects} --grid-step {grid_step} "
        f"--angles {n_angles} --shard-size {shard_size} --modes {','.join(modes)} "
        f"--rounds {rounds} --ceiling-rounds {ceiling_rounds}",
        "throughput": throughput,
        "speedup_2_over_1": speedup,
        # What this machine allows two processes at all, and the speedup as a share of it.
        "machine_ceiling": side_by_side,
        "speedup_of_ceiling": of_ceiling,
        "goals": {
            "speedup_at_least": SPEEDUP_GOAL,
            "overhead_below": OVERHEAD_GOAL,
            "objects_at_least": GOAL_OBJECTS,
            **judged(speedup, SPEEDUP_GOAL, throughput, n_objects),
            # The closest real form of the goal where the machine allows less than 2x.
            "against_ceiling": None
            if of_ceiling is None
            else {
                "speedup_of_ceiling_at_least": CEILING_SHARE_GOAL,
                **judged(of_ceiling, CEILING_SHARE_GOAL, throughput, n_objects),
            },
        },
        "api_latency": latency,
    }


def judged(
    speedups: dict[str, float], at_least: float, throughput: dict[str, Any], n_objects: int
) -> dict[str, Any]:
    """The goal per mode (``met_by``) and for the service's next job (``met``): its speedup
    (or share of the ceiling) ``at_least``, its 2-worker job under ``OVERHEAD_GOAL`` of worker
    time outside objects, and at least ``GOAL_OBJECTS`` objects."""
    met_by = {
        name: speedups[name] >= at_least
        and runs["2"]["overhead_share"] < OVERHEAD_GOAL
        and n_objects >= GOAL_OBJECTS
        for name, runs in throughput.items()
    }
    return {"met_by": met_by, "met": met_by.get("service_next_job")}


def warm_cache(entries: list[CorpusEntry], cache: Path) -> None:
    """Prepare ``entries`` into the cache root ``cache`` (the jobs' ``$GMD_CACHE_DIR``), so
    that no job of the benchmark prepares: every one, its first included, sees the same."""
    for entry in entries:
        prepare_object(load_mesh(entry.path), GripperSpec(), cache_dir=cache)


def worker_order(rounds: int) -> list[int]:
    """Worker counts in the order their jobs run: 1, 2, then 2, 1, and so on, each round the
    last one reversed, so that a steady drift of the machine's speed falls on both counts."""
    return [w for r in range(rounds) for w in ((1, 2) if r % 2 == 0 else (2, 1))]


def pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Several runs of one job with one worker count (``_costs`` of each) as one: objects a
    minute over their summed wall time, the shares of worker time weighted by each run's
    worker time, the mean job and object seconds; each run is listed under ``runs``. One
    run is returned as it is."""
    if len(runs) == 1:
        return runs[0]
    worker_seconds = sum(run["worker_seconds"] for run in runs)

    def share(get: Callable[[dict[str, Any]], float]) -> float:
        return sum(get(run) * run["worker_seconds"] for run in runs) / worker_seconds

    spans = [run["job_seconds"] for run in runs]
    return {
        "objects": runs[0]["objects"],
        "job_seconds": statistics.fmean(spans),
        "objects_per_minute": sum(run["objects"] for run in runs) / sum(spans) * 60,
        "worker_seconds": worker_seconds,
        "object_seconds": statistics.fmean(run["object_seconds"] for run in runs),
        "overhead_share": share(lambda run: run["overhead_share"]),
        "outside_objects": {
            part: share(lambda run, part=part: run["outside_objects"][part])
            for part in runs[0]["outside_objects"]
        },
        "runs": runs,
    }


def machine_ceiling(
    entries: list[CorpusEntry], params: JobParams, cache: Path, rounds: int
) -> dict[str, Any]:
    """How much faster two processes side by side get through the objects ``entries`` than
    one alone, with no Ray and no factory around them: the most two workers can gain on this
    machine.

    Each process imports the pipeline, loads the job's evaluator and annotates the first
    entry once to warm up, waits for the others at a barrier, then annotates every entry;
    only that is timed. One process and two run in the order ``worker_order(rounds)`` gives.
    """
    spawn = multiprocessing.get_context("spawn")  # a fresh interpreter, as a Ray worker's
    measured: dict[int, list[dict[str, float]]] = {1: [], 2: []}
    for processes in worker_order(rounds):
        measured[processes] += _side_by_side(spawn, processes, entries, params, cache)
    return {"objects": len(entries), "rounds": rounds, "alone": measured[1], "two": measured[2]}


def pooled_ceiling(ceilings: list[dict[str, Any]]) -> dict[str, Any]:
    """Several ``machine_ceiling`` measurements as one: the speedup two processes side by side
    gave over one alone (twice the median seconds alone over the median seconds of a process
    of the two), and how much more CPU time the same objects took beside another process."""
    alone = [run for ceiling in ceilings for run in ceiling["alone"]]
    two = [run for ceiling in ceilings for run in ceiling["two"]]

    def median(runs: list[dict[str, float]], key: str) -> float:
        return statistics.median(run[key] for run in runs)

    alone_seconds, side_by_side_seconds = median(alone, "wall_seconds"), median(two, "wall_seconds")
    return {
        "objects": ceilings[0]["objects"],
        "alone_seconds": alone_seconds,
        "side_by_side_seconds": side_by_side_seconds,
        "cpu_growth": median(two, "cpu_seconds") / median(alone, "cpu_seconds") - 1,
        "speedup": 2 * alone_seconds / side_by_side_seconds,
        "measurements": ceilings,
    }


def _side_by_side(
    spawn: Any, processes: int, entries: list[CorpusEntry], params: JobParams, cache: Path
) -> list[dict[str, float]]:
    barrier, results = spawn.Barrier(processes), spawn.Queue()
    started = [
        spawn.Process(
            target=_timed_objects, args=(entries, params.to_dict(), str(cache), barrier, results)
        )
        for _ in range(processes)
    ]
    for process in started:
        process.start()
    deadline = time.monotonic() + CEILING_TIMEOUT_S
    measured: list[dict[str, float]] = []
    try:
        while len(measured) < processes:
            try:
                measured.append(results.get(timeout=1.0))
                continue
            except queue.Empty:
                pass
            # A process that died leaves the other waiting at the barrier: say so at once.
            crashed = [process.exitcode for process in started if process.exitcode]
            if crashed or time.monotonic() > deadline:
                for process in started:
                    process.kill()
                raise RuntimeError(
                    "a process of the machine's ceiling "
                    + (f"exited with {crashed}" if crashed else f"ran over {CEILING_TIMEOUT_S} s")
                )
        return measured
    finally:
        for process in started:
            process.join(timeout=60)
            if process.is_alive():
                process.kill()
                process.join()


def _timed_objects(
    entries: list[CorpusEntry], params: dict[str, Any], cache: str, barrier: Any, results: Any
) -> None:
    job = JobParams.from_dict(params)
    decider = cached_evaluator(job.spec.evaluator, None, job.gripper.friction)
    process_object(entries[0], job, Path(cache), decider)
    barrier.wait()
    wall, cpu = time.perf_counter(), time.process_time() + children_cpu_seconds()
    rows = [process_object(e, job, Path(cache), decider).record for e in entries]
    results.put(
        {
            "wall_seconds": time.perf_counter() - wall,
            "cpu_seconds": time.process_time() + children_cpu_seconds() - cpu,
            "failed_objects": sum(row.status != "ok" for row in rows),
        }
    )


def _costs(
    workers: int,
    n_objects: int,
    span: float,
    dataset: Path,
    timings: dict[str, float],
) -> dict[str, Any]:
    """One job's throughput and where its worker time went, from its wall time ``span`` and
    the coordinator's ``timings`` (``JobProgress.timings``)."""
    object_seconds = sum(open_dataset(str(dataset)).objects().column("seconds").to_pylist())
    worker_seconds = workers * span
    setup = workers * (span - timings["seconds"])
    ray = workers * timings["ray_seconds"]  # every worker waits for Ray
    tasks = timings["task_seconds"]
    return {
        "objects": n_objects,
        "job_seconds": span,
        "objects_per_minute": n_objects / span * 60,
        "worker_seconds": worker_seconds,
        "object_seconds": object_seconds,
        "overhead_share": 1 - object_seconds / worker_seconds,
        # Where the worker time outside objects went, as shares of all worker time.
        "outside_objects": {
            "job_setup": setup / worker_seconds,
            "ray_start": ray / worker_seconds,
            "shard_writing": (tasks - object_seconds) / worker_seconds,
            "between_tasks": 1 - (setup + ray + tasks) / worker_seconds,
        },
    }


def _one_shot_job(
    out: Path, env: dict[str, str], gmd: list[str], job: list[str], workers: int
) -> dict[str, Any]:
    done = subprocess.run(
        [*gmd, "run", *job, "--workers", str(workers), "--out", str(out), "--no-progress"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    summary = json.loads(done.stdout[done.stdout.index("{") :])
    timings = {
        "seconds": summary["seconds"],
        "ray_seconds": summary["ray_start_seconds"],
        "task_seconds": summary["task_seconds"],
    }
    # gmd run's clock starts after the job's setup: none is counted.
    return _costs(workers, summary["objects"], summary["seconds"], out, timings)


def _service_jobs(
    work: Path, env: dict[str, str], gmd: list[str], job: list[str], workers: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Two identical jobs through a coordinator on a running ``workers``-CPU cluster: the
    costs of the first (the coordinator joins Ray, its workers import the pipeline) and of
    the next."""
    work.mkdir(parents=True)
    url = sqlite_url(work / "jobs.db")
    datasets = [work / "first", work / "next"]
    job_ids = []
    for dataset in datasets:  # queued in order: the coordinator takes the oldest first
        done = subprocess.run(
            [*gmd, "submit", *job, "--out", str(dataset), "--db", url],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        job_ids.append(json.loads(done.stdout[done.stdout.index("{") :])["job_id"])
    head, address, ray_temp = _start_head(workers, env)
    try:
        subprocess.run(
            [*gmd, "coordinator", "--once", "--address", address, "--db", url],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    finally:
        _stop_head(head, ray_temp)
    store = JobStore(url)
    costs = []
    for job_id, dataset in zip(job_ids, datasets, strict=True):
        record = store.job(job_id)
        if record.state != "succeeded":
            raise RuntimeError(f"the benchmark's job {job_id} ended {record.state}: {record.error}")
        final = [e for e in store.events(job_id) if e.kind == "state"][-1]
        span = (record.finished - record.started).total_seconds()
        costs.append(_costs(workers, record.objects_total, span, dataset, final.data["timings"]))
    return costs[0], costs[1]


def _start_head(
    workers: int, env: dict[str, str], attempts: int = 3
) -> tuple[subprocess.Popen, str, str]:
    """A Ray head with ``workers`` CPUs that answers ``ray status``: (process, address,
    temp dir). A head that exits while starting (its free port taken meanwhile, say) is
    tried again on a new port; its log says why the last one failed."""
    ray = str(Path(sys.executable).parent / "ray")
    for attempt in range(attempts):
        address = f"127.0.0.1:{free_port()}"
        # Ray's socket paths must stay short: a folder of our own under /tmp.
        ray_temp = tempfile.mkdtemp(prefix="gmdray-", dir="/tmp")
        log = Path(ray_temp) / "head.log"
        with log.open("w") as sink:
            head = subprocess.Popen(
                [ray, "start", "--head", "--port", address.rsplit(":", 1)[1]]
                + ["--num-cpus", str(workers)]
                + ["--object-store-memory", str(LOCAL_OBJECT_STORE_BYTES)]
                + ["--include-dashboard=false", "--disable-usage-stats", "--temp-dir", ray_temp]
                + ["--block"],  # stops what it started when it is terminated
                env=env,
                stdout=sink,
                stderr=subprocess.STDOUT,
            )
        if _wait_for_cluster(address, env, head):
            return head, address, ray_temp
        output = log.read_text()[-2000:]
        _stop_head(head, ray_temp)
        if attempt == attempts - 1:
            raise RuntimeError(f"no Ray head came up in {attempts} tries; the last said:\n{output}")
    raise AssertionError("unreachable")


def _stop_head(head: subprocess.Popen, ray_temp: str) -> None:
    head.terminate()
    try:
        head.wait(timeout=60)
    except subprocess.TimeoutExpired:
        head.kill()
        head.wait()
    shutil.rmtree(ray_temp, ignore_errors=True)


def _wait_for_cluster(
    address: str, env: dict[str, str], head: subprocess.Popen, seconds: float = 120.0
) -> bool:
    """Whether ``ray status`` answers for the cluster (as compose's health check asks)
    within ``seconds``; False at once when the head process has exited."""
    ray = str(Path(sys.executable).parent / "ray")
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and head.poll() is None:
        status = subprocess.run(
            [ray, "status", f"--address={address}"], env=env, capture_output=True, timeout=60
        )
        if status.returncode == 0:
            return True
        time.sleep(1.0)
    return False
