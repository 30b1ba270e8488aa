"""``gmd bench``: measured speeds, printed as JSON. Quote medians measured side by side."""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from gmd.workers.physics import TrialParams


def _machine() -> str:
    """CPU model and core count, for the record next to every figure."""
    model = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


RAW_STEPS = 2000
STEPS_PER_TRIAL = sum(
    getattr(TrialParams(), f"{phase}_steps") for phase in ("descend", "close", "lift", "hold")
)


def bench_trials(n_objects: int = 3, max_trials: int = 200, seed: int = 0) -> dict[str, Any]:
    """Per-core speed of the contacts group and the nominal PyBullet trial on demo objects.

    Runs in this process on one core: prepares each object (cached), samples at the paper's
    density, times ``compute_contacts`` over all candidates and ``run_trials`` over up to
    ``max_trials`` force-closure grasps drawn with ``seed``.
    """
    from gmd.workers.contacts import centre_on_contacts, compute_contacts, ray_backend
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.physics import PhysicsWorld, world_for
    from gmd.workers.preparation import prepare_object
    from gmd.workers.sampling import sample_candidates

    gripper = GripperSpec()
    rng = np.random.default_rng(seed)
    rows = []
    backend = None
    for entry in demo_corpus()[:n_objects]:
        prepared = prepare_object(load_mesh(entry.path), gripper)
        sampled = sample_candidates(prepared.mesh.bounds, gripper.max_opening)
        backend = ray_backend(prepared.mesh)
        started = time.perf_counter()
        contacts = compute_contacts(prepared.mesh, sampled, gripper)
        grasps, contacts, _ = centre_on_contacts(prepared.mesh, sampled, contacts, gripper)
        contact_seconds = time.perf_counter() - started
        closure = np.flatnonzero(contacts.metrics["force_closure"] == 1)
        chosen = rng.choice(closure, size=min(max_trials, len(closure)), replace=False)
        world = world_for(gripper)
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        started = time.perf_counter()
        world.run_trials(grasps.centers[chosen], grasps.phis[chosen])
        trial_seconds = time.perf_counter() - started
        # The naive way: build the bodies again for every trial instead of restoring state.
        reloaded = chosen[: max(1, len(chosen) // 4)]
        started = time.perf_counter()
        for i in reloaded:
            world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
            world.run_trials(grasps.centers[i : i + 1], grasps.phis[i : i + 1])
        reload_seconds = time.perf_counter() - started
        # Naiver still: a fresh world (table, gripper, object) for every trial.
        started = time.perf_counter()
        for i in reloaded:
            fresh = PhysicsWorld(gripper)
            fresh.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
            fresh.run_trials(grasps.centers[i : i + 1], grasps.phis[i : i + 1])
            fresh.close()
        rebuild_seconds = time.perf_counter() - started
        # PyBullet's raw stepping rate with the same bodies, hand resting beside the object.
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        started = time.perf_counter()
        for _ in range(RAW_STEPS):
            world.p.stepSimulation(physicsClientId=world.client)
        raw_steps_per_s = RAW_STEPS / (time.perf_counter() - started)
        rows.append(
            {
                "object": entry.object_id,
                "candidates": len(sampled),
                "grasps_after_centring": len(grasps),
                "in_force_closure": len(closure),
                "convex_parts": prepared.convex_parts,
                "contacts_candidates_per_s": len(sampled) / contact_seconds,
                "trials_timed": len(chosen),
                "trials_per_s": len(chosen) / trial_seconds if len(chosen) else None,
                "trials_per_s_reloading_object": len(reloaded) / reload_seconds,
                "trials_per_s_rebuilding_world": len(reloaded) / rebuild_seconds,
                "raw_steps_per_s": raw_steps_per_s,
                "steps_per_trial": STEPS_PER_TRIAL,
            }
        )
    trial_rates = [r["trials_per_s"] for r in rows if r["trials_per_s"]]
    reload_ratio = [r["trials_per_s"] / r["trials_per_s_reloading_object"] for r in rows]
    rebuild_ratio = [r["trials_per_s"] / r["trials_per_s_rebuilding_world"] for r in rows]
    raw_share = [r["trials_per_s"] * STEPS_PER_TRIAL / r["raw_steps_per_s"] for r in rows]
    return {
        "benchmark": "trials",
        "machine": _machine(),
        "ray_backend": backend,
        "objects": rows,
        "trials_per_s_per_core_median": float(np.median(trial_rates)) if trial_rates else None,
        "trials_per_s_per_core_range": [min(trial_rates), max(trial_rates)]
        if trial_rates
        else None,
        "restore_over_reload_object_median": float(np.median(reload_ratio)),
        "restore_over_rebuild_world_median": float(np.median(rebuild_ratio)),
        "trial_stepping_over_raw_stepping_median": float(np.median(raw_share)),
        "candidates_per_object_median": float(np.median([r["candidates"] for r in rows])),
        "contacts_candidates_per_s_median": float(
            np.median([r["contacts_candidates_per_s"] for r in rows])
        ),
    }


# Candidates timed per object for each posteriori group (each is a full PyBullet trial or
# more); the priori groups are timed over every candidate.
POSTERIORI_SAMPLE = {"trial": 40, "shake": 20, "robust_trials": 8, "contrastive": 8}


def bench_metrics(n_objects: int = 3, seed: int = 0) -> dict[str, Any]:
    """Seconds per candidate of each metric group on demo objects at the paper's density.

    Each group is timed alone: the groups it needs are computed first and not counted. Also
    times the batched epsilon against one qhull call per grasp on the same candidates.
    """
    import datetime

    from gmd.schema.metrics import GROUP_SPECS, POSTERIORI_GROUPS
    from gmd.workers.contacts import centre_on_contacts, compute_contacts, ray_backend
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.metrics import MetricStore, ObjectContext
    from gmd.workers.preparation import prepare_object
    from gmd.workers.sampling import sample_candidates
    from gmd.workers.wrench import epsilon_by_hull, primitive_wrenches, wrench_metrics

    gripper = GripperSpec()
    rng = np.random.default_rng(seed)
    rows, backend = [], None
    eps_batched = eps_hull = 0.0
    eps_grasps = 0
    for entry in demo_corpus()[:n_objects]:
        prepared = prepare_object(load_mesh(entry.path), gripper)
        sampled = sample_candidates(prepared.mesh.bounds, gripper.max_opening)
        backend = ray_backend(prepared.mesh)
        contacts = compute_contacts(prepared.mesh, sampled, gripper)
        grasps, _, _ = centre_on_contacts(prepared.mesh, sampled, contacts, gripper)
        context = ObjectContext(
            prepared.mesh,
            grasps,
            prepared.com,
            prepared.mass,
            prepared.collision_path,
            prepared.body_pose,
            gripper,
            seed=seed,
            object_id=entry.object_id,
        )
        store = MetricStore(context)
        found = None
        costs = {}
        for group in GROUP_SPECS:
            if group in (*POSTERIORI_GROUPS, "contrastive"):
                pool = found if found is not None and len(found) else np.arange(len(grasps))
                size = min(POSTERIORI_SAMPLE[group], len(pool))
                indices = np.sort(rng.choice(pool, size=size, replace=False))
            else:
                indices = np.arange(len(grasps))
            for required in GROUP_SPECS[group].requires:
                store.compute(required, indices)
            before = store.seconds[group]
            computed = store.compute(group, indices)
            costs[group] = (store.seconds[group] - before) / max(len(computed), 1)
            if group == "contacts":
                # Trials are timed on grasps with contacts, where they do real work.
                found = np.flatnonzero(store.values["contact_found"] == 1)
        # Epsilon both ways on the same grasps with contacts (at most 2000 for the loop).
        sample = found[:2000]
        closure = store.values["force_closure"][sample] == 1
        points, normals = store.points[sample], -store.normals[sample]
        started = time.perf_counter()
        wrench_metrics(points, normals, closure, prepared.com, context.radius, gripper.friction)
        eps_batched += time.perf_counter() - started
        _, wrenches = primitive_wrenches(
            points, normals, prepared.com, context.radius, gripper.friction
        )
        started = time.perf_counter()
        for w in wrenches:
            epsilon_by_hull(w)
        eps_hull += time.perf_counter() - started
        eps_grasps += len(sample)
        rows.append(
            {
                "object": entry.object_id,
                "candidates": len(sampled),
                "grasps": len(grasps),
                "with_contacts": len(found),
                "convex_parts": prepared.convex_parts,
                "seconds_per_candidate": costs,
            }
        )
    groups = {}
    for group in GROUP_SPECS:
        values = [row["seconds_per_candidate"][group] for row in rows]
        groups[group] = {"median": float(np.median(values)), "range": [min(values), max(values)]}
    return {
        "benchmark": "metrics",
        "date": datetime.date.today().isoformat(),
        "command": f"gmd bench metrics --objects {n_objects} --seed {seed}",
        "machine": _machine(),
        "ray_backend": backend,
        "objects": rows,
        "groups": groups,
        "epsilon": {
            "grasps": eps_grasps,
            "batched_s_per_grasp": eps_batched / max(eps_grasps, 1),
            "hull_s_per_grasp": eps_hull / max(eps_grasps, 1),
            "speedup": eps_hull / eps_batched if eps_batched else None,
        },
    }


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
    import datetime

    from gmd.schema.metrics import GROUP_SPECS
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.pipeline import JobParams, evaluator_for, label_grasps, object_metrics
    from gmd.workers.sampling import SamplingParams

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
                "label": decided["label"],
                "stage": decided["stage"],
            }
            if name == "exhaustive":
                # The fine model's verdict on every grasp, as if there were no coarse stage.
                runs[name]["fine_all"] = model.fine.accept(
                    *model.fine.probabilities(store.matrix())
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
        "machine": _machine(),
        "command": f"gmd bench lazy --objects {n_objects} --grid-step {grid_step} "
        f"--angles {n_angles}",
        "evaluator": {"id": model.evaluator_id, "content_hash": model.content_hash},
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


def bench_service(
    n_objects: int = 6, grid_step: float = 0.01, n_angles: int = 10, seconds: float = 10.0
) -> dict[str, Any]:
    """The factory's own costs, on this machine, in one run.

    1. Throughput: the same job with 1 and then 2 local workers (``gmd run`` in a fresh
       process each, the preparation cache warmed first so both see the same).
    2. Overhead: the share of worker time not spent inside objects (Ray, the shard task's
       writing, the driver's commits), from the 2-worker run.
    3. API latency: ``gmd serve`` on localhost answering ``GET /v1/jobs/{id}`` at 100
       requests per second for ``seconds`` while a coordinator runs a job.
    """
    import asyncio
    import datetime
    import json as jsonlib
    import os as _os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from gmd.schema import open_dataset
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.preparation import prepare_object

    work = Path(tempfile.mkdtemp(prefix="gmd-bench-service-"))
    cache = work / "cache"
    env = {**_os.environ, "GMD_CACHE_DIR": str(cache), "RAY_AUTH_MODE": "disabled"}
    for entry in demo_corpus()[:n_objects]:  # warm the cache: both runs skip preparation
        prepare_object(load_mesh(entry.path), GripperSpec(), cache_dir=cache / "prepared")
    gmd = [sys.executable, "-m", "gmd.services.cli"]
    job = [
        "--demo",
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
        "1",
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
        summary = jsonlib.loads(done.stdout[done.stdout.index("{") :])
        object_seconds = sum(open_dataset(str(out)).objects().column("seconds").to_pylist())
        runs[workers] = {
            "wall_seconds": wall,
            "job_seconds": summary["seconds"],
            "objects_per_minute": n_objects / summary["seconds"] * 60,
            "object_seconds": object_seconds,
            "overhead_share": 1 - object_seconds / (workers * summary["seconds"]),
        }

    latency = _api_latency(work, env, gmd, job, seconds, asyncio)
    return {
        "benchmark": "service",
        "date": datetime.date.today().isoformat(),
        "machine": _machine(),
        "command": f"gmd bench service --objects {n_objects}",
        "throughput": {str(k): v for k, v in runs.items()},
        "speedup_2_over_1": runs[2]["objects_per_minute"] / runs[1]["objects_per_minute"],
        "api_latency": latency,
    }


def _api_latency(work, env, gmd, job, seconds, asyncio) -> dict[str, Any]:
    import socket
    import subprocess

    import httpx

    from gmd.services.coordinator import submit_job
    from gmd.services.store import JobStore, sqlite_url
    from gmd.workers.pipeline import JobParams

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


# Leaks planted by ``bench_soak(leak_bytes=...)``, to show that its check catches one.
_PLANTED: list[bytearray] = []


def bench_soak(
    n_objects: int = 500,
    warmup: int = 100,
    max_growth_mb: float = 10.0,
    leak_bytes: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """Memory over a long run: annotate ``n_objects`` demo objects (the corpus cycled, a new
    seed each pass) in this one process, as a worker would without being recycled, and
    record its RSS after each.

    The trend is the least-squares slope of RSS against objects after ``warmup`` objects
    (caches and allocator arenas fill first); it passes when the slope, over 100 objects,
    stays under ``max_growth_mb``. ``leak_bytes`` keeps that many bytes per object alive on
    purpose: the same check must then fail.
    """
    import dataclasses

    import psutil

    from gmd.workers.corpus import demo_corpus
    from gmd.workers.pipeline import JobParams, process_object
    from gmd.workers.rendering import CameraParams
    from gmd.workers.sampling import SamplingParams

    if n_objects <= warmup + 2:
        raise ValueError(f"--objects must exceed the warm-up ({warmup}) by at least 3")
    # Small jobs: every stage runs (load, prepare, sample, metrics, trials, render, label),
    # so each has its chance to leak, at a few objects per second.
    params = JobParams(
        sampling=SamplingParams(grid_step=0.025, n_angles=4),
        camera=CameraParams(n_views=2, width=96, height=96),
        evaluator="provisional",  # the evaluator's own memory is covered by its loading once
    )
    corpus = demo_corpus()
    process = psutil.Process()
    rss, seconds = [], []
    started = time.perf_counter()
    for index in range(n_objects):
        entry = corpus[index % len(corpus)]
        run = dataclasses.replace(params, seed=seed + index // len(corpus))
        process_object(entry, run, None)
        if leak_bytes:
            _PLANTED.append(bytearray(b"x" * leak_bytes))
        rss.append(process.memory_info().rss / 2**20)
        seconds.append(time.perf_counter() - started)
    steady = np.asarray(rss[warmup:])
    slope = float(np.polyfit(np.arange(len(steady)), steady, 1)[0])
    _PLANTED.clear()
    return {
        "benchmark": "soak",
        "machine": _machine(),
        "objects": n_objects,
        "warmup": warmup,
        "seconds": round(seconds[-1], 1),
        "rss_mb": {
            "start": round(rss[0], 1),
            "after_warmup": round(rss[warmup], 1),
            "end": round(rss[-1], 1),
            "max": round(max(rss), 1),
        },
        "slope_mb_per_100_objects": round(slope * 100, 3),
        "max_growth_mb_per_100_objects": max_growth_mb,
        "flat": slope * 100 < max_growth_mb,
        "leak_bytes_per_object": leak_bytes,
        "samples": [round(v, 1) for v in rss],
    }


PAPER_CORPUS = 20_000  # objects in the paper's corpus (§4)
CPU_GOAL = 10.0  # CPU-seconds per object at the paper's density, default evaluator


def _pipeline_task(entry, params_dict: dict, cache_dir: str, dataset_root: str) -> dict:
    """One object in a fresh process: annotate it, write it as a shard, and measure."""
    import resource

    from gmd.workers.physics import world_for
    from gmd.workers.pipeline import JobParams, evaluator_for, process_object, write_results
    from gmd.workers.rendering import renderer_for

    params = JobParams.from_dict(params_dict)
    # What a worker does once, not per object: load the evaluator, open the EGL context,
    # build the physics world (each is cached per process, so only a first task pays).
    started = time.perf_counter()
    evaluator_for(params.evaluator)
    renderer_for(params.camera.width, params.camera.height)
    world_for(params.gripper)
    startup = time.perf_counter() - started
    children_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_before = time.process_time()
    result = process_object(entry, params, Path(cache_dir))
    seconds = dict(result.stage_seconds)
    started = time.perf_counter()
    if result.row["status"] == "ok":
        write_results(f"shard-{entry.object_id.replace('/', '_')}", [result], params, dataset_root)
    seconds["write"] = time.perf_counter() - started
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    own = resource.getrusage(resource.RUSAGE_SELF)
    # The sandbox's forked children load and prepare: their CPU time is the object's too.
    children_cpu = (children.ru_utime - children_before.ru_utime) + (
        children.ru_stime - children_before.ru_stime
    )
    row = result.row
    return {
        "object": entry.object_id,
        "status": row["status"],
        "error": row.get("error"),
        "cpu_seconds": time.process_time() - cpu_before + children_cpu,
        "wall_seconds": row["seconds"] + seconds["write"],
        "stage_seconds": seconds,
        "group_candidates": dict(result.group_candidates),
        "candidates": row.get("n_candidates"),
        "grasps": row.get("n_unique"),
        "trials": row.get("n_trials"),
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
) -> dict[str, Any]:
    """The cost of a job per object and per stage, at the paper's density by default.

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
    import datetime
    import multiprocessing
    import statistics
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from gmd.schema.metrics import GROUP_SPECS
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.pipeline import JobParams
    from gmd.workers.sampling import SamplingParams

    sampling = SamplingParams()
    sampling = dataclasses.replace(
        sampling,
        grid_step=grid_step or sampling.grid_step,
        n_angles=n_angles or sampling.n_angles,
    )
    params = JobParams(sampling=sampling, seed=seed, shard_size=1)
    runs = {"lazy": params}
    if exhaustive:
        runs["exhaustive"] = dataclasses.replace(params, groups=tuple(GROUP_SPECS))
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
            futures = [pool.submit(_pipeline_task, e, job.to_dict(), cache, out) for e in entries]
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
        "machine": _machine(),
        "date": datetime.date.today().isoformat(),
        "objects": [e.object_id for e in entries],
        "workers": workers,
        "density": {"grid_step": sampling.grid_step, "n_angles": sampling.n_angles},
        "camera": {"views": params.camera.n_views, "size": params.camera.width},
        "evaluator": params.evaluator,
        "cpu_seconds_per_object": cpu,
        "goal_cpu_seconds_per_object": CPU_GOAL,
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
    from gmd.schema.metrics import GROUP_SPECS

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
            "exhaustive_trials": row["grasps"] * (1 + params.metrics.robust_trials),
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
