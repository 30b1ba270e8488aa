"""Run a job on Ray: split the corpus into shards, one task per shard, commit as they finish.

This is the embedded coordinator behind ``gmd run``: a local Ray started in process, or an
existing cluster by address. Work in flight is bounded, results are collected with
``ray.wait``, and each shard is committed exactly once (shards already in the manifest are
skipped, so re-running the same command resumes an interrupted job).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from gmd.schema.shards import ObjectOutcome, ShardCounts, ShardSummary
from gmd.schema.writer import commit_shard, create_dataset, read_manifest, remove_stale_temps
from gmd.services.jobs import job_corpus, job_evaluator, stored_params
from gmd.services.raytasks import (
    CLUSTER_LOST_EXIT,
    BoundedTasks,
    ClusterLost,
    ClusterWatch,
    TaskTimedOut,
    cluster_answers,
    default_in_flight,
    fetch_once,
    init_ray,
)
from gmd.services.store import JobStore
from gmd.workers.corpus import CorpusEntry
from gmd.workers.params import JobParams
from gmd.workers.pipeline import process_shard
from gmd.workers.scene_draws import annotations, job_items, member_ids

# Workers are recycled after about this many objects, a guard: PyBullet and GL contexts are
# known to leak, though `gmd bench soak` measures 0.44 MB per 100 objects today. Counted in
# objects, not tasks, so that small shards do not pay a new worker's start and import of the
# pipeline (about 5 s) every few objects; the default shard of 4 gives 100 tasks a worker.
OBJECTS_PER_WORKER = 400
# Ray retries a task whose worker died this many times.
LOST_WORKER_RETRIES = 3
# Our own retries of a shard whose task raised (objects fail alone; this is for the rest,
# such as a full disk). After them the shard is reported failed and the job goes on.
ERROR_RETRIES = 2
# A job's end is planned in shards that shrink to one object, so that the workers finish
# within about an object of each other instead of all but one waiting while the last whole
# shard runs (4-object shards on 2 workers left them idle 6.7 % of the time: BENCHMARKS.md,
# run K). A shard holds min(K, ceil(objects left / TAPER_WORKERS)) objects: guided
# self-scheduling with a fixed divisor, so the last TAPER_WORKERS x (K - 1) objects come in
# shards of K - 1 down to 1. Fixed, not the cluster's size: a resumed job must plan the same
# shards whatever its workers. The job record names the plan (SHARD_PLAN), so a dataset
# written under another plan is never resumed under this one.
TAPER_WORKERS = 16
SHARD_PLAN = f"tapered-{TAPER_WORKERS}"


@dataclass
class JobProgress:
    total_objects: int
    done: int = 0
    failed: int = 0
    grasps: int = 0
    positives: int = 0
    images: int = 0
    shards_committed: int = 0
    shards_skipped: int = 0
    shards_failed: list[dict[str, str]] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    errors: list[ObjectOutcome] = field(default_factory=list)
    cancelled: bool = False
    lost_lease: bool = False  # another coordinator holds the job now
    # Where the job's time went besides objects: starting or joining Ray, and the shard
    # tasks' own wall time (their objects, the shard's writing) summed over tasks.
    ray_seconds: float = 0.0
    task_seconds: float = 0.0

    def add(self, counts: ShardCounts) -> None:
        """Count a finished shard, from its summary or its manifest entry."""
        self.done += counts.objects
        self.failed += counts.failed
        self.grasps += counts.grasps
        self.positives += counts.positives
        self.images += counts.images

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def end_state(self) -> tuple[str, str | None]:
        """The state the job ends in and why: ``cancelled``; ``failed`` when a shard failed
        after its retries or every object failed (with the commonest reason, so that one
        missing library does not pass as a finished job); else ``succeeded``, with a note
        of how many objects failed where some did."""
        if self.cancelled:
            return "cancelled", None
        if self.shards_failed:
            failed = ", ".join(s["shard_id"] for s in self.shards_failed)
            return "failed", f"shards failed after retries: {failed}"
        if self.failed and self.failed >= self.done:
            return "failed", f"every object failed ({self.failed}){self._commonest_reason()}"
        if self.failed:
            return "succeeded", f"{self.failed} of {self.done} objects failed" + (
                self._commonest_reason()
            )
        return "succeeded", None

    def _commonest_reason(self) -> str:
        # Only this run's failures carry a reason; a resumed shard's are counts.
        reasons = Counter((e.error or "unknown reason").splitlines()[0][:300] for e in self.errors)
        if not reasons:
            return ""
        reason, count = reasons.most_common(1)[0]
        return f"; the commonest reason ({count} of them): {reason}"

    def timings(self) -> dict[str, float]:
        """Seconds so far: the job's run, joining or starting Ray, the shard tasks summed."""
        return {
            "seconds": round(self.elapsed, 2),
            "ray_seconds": round(self.ray_seconds, 2),
            "task_seconds": round(self.task_seconds, 2),
        }


def tasks_per_worker(shard_size: int) -> int:
    """Shard tasks a Ray worker runs before it is replaced (``max_calls``): about
    ``OBJECTS_PER_WORKER`` objects, and at least one task."""
    return max(1, OBJECTS_PER_WORKER // shard_size)


def _shard_task(
    shard_id: str,
    members: list[CorpusEntry],
    params: JobParams,
    out: str,
    cache_dir: str | None,
    decider_box: tuple[Any],
) -> ShardSummary:
    """``process_shard`` as a Ray task, with the job's evaluator behind a boxed ref."""
    decider = fetch_once(decider_box[0])
    return process_shard(shard_id, members, params, out, cache_dir, decider)


def task_timeout(params: JobParams) -> float:
    """Seconds a shard task may take from its submission: each of its objects' limit, twice
    (it may first wait for a CPU behind the tasks in flight), and a minute to write."""
    per_item = params.limits.object_seconds * (params.spec.scene_range or (1, 1))[1]
    return 2 * params.spec.shard_size * per_item + 60.0


def shard_plan(entries: list, shard_size: int) -> list[tuple[str, list]]:
    """Deterministic shard ids and members: the corpus (or a job's scenes) in order, in
    shards of ``shard_size`` items that shrink towards the end (``TAPER_WORKERS``); the same
    items and shard size always give the same shards."""
    if shard_size < 1:
        raise ValueError(f"shard size must be at least 1, got {shard_size}")
    plan, start = [], 0
    while start < len(entries):
        left = len(entries) - start
        size = min(shard_size, math.ceil(left / TAPER_WORKERS))
        plan.append((f"shard-{len(plan):05d}", entries[start : start + size]))
        start += size
    return plan


def run_job(
    entries: list[CorpusEntry],
    out: str | os.PathLike,
    params: JobParams,
    workers: int | None = None,
    address: str | None = None,
    cache_dir: str | None = None,
    on_progress: Callable[[JobProgress], None] | None = None,
    store: JobStore | None = None,
    job_id: str | None = None,
    registry: Path | None = None,
    still_ours: Callable[[], bool] | None = None,
    on_cluster_lost: Callable[[], None] | None = None,
) -> JobProgress:
    """Annotate ``entries`` into the dataset at ``out`` and return the final progress.

    With a ``store`` the job's shards, objects and events are recorded there as well, and a
    cancel requested through the store stops the job (in-flight tasks are cancelled; what
    was committed stays). ``registry`` is where the job's evaluator is installed
    (``gmd.evaluator.registry``).
    A shard task that runs longer than its objects' time limits allow is cancelled and its
    shard failed with the reason. ``still_ours`` (the coordinator's lease) is asked before
    each commit; when it says no, the job stops and another coordinator finishes it.

    On a joined cluster (``address``) a watch checks that the cluster answers: when it stops
    (the head died or restarted), a Ray call that fails raises ``ClusterLost``, and one that
    hangs is cut short by ``on_cluster_lost``, called from the watch's thread (by default:
    say so and exit with ``CLUSTER_LOST_EXIT``). Committed shards are safe either way; the
    job resumes from them.
    """
    out = Path(out).resolve()
    evaluator, decider = job_evaluator(params, registry)
    job = {
        "params": params.to_dict(),
        "objects": [e.object_id for e in entries],
        # A changed evaluator is another job, even under the same name.
        "evaluator_hash": evaluator.get("content_hash"),
        "shard_plan": SHARD_PLAN,
    }
    create_dataset(out, job=job, gripper=params.gripper.to_dict(), evaluator=evaluator)
    remove_stale_temps(out)
    committed = read_manifest(out)["shards"]
    # A job of scenes shards its scenes, drawn from the seed: a resumed job plans the same.
    items = job_items(entries, params.spec)
    plan = shard_plan(items, params.spec.shard_size)
    progress = JobProgress(total_objects=annotations(items))
    for shard_id, _ in plan:
        if shard_id in committed:
            progress.shards_skipped += 1
            progress.add(ShardCounts.from_dict(committed[shard_id]))
    if store is not None:
        store.plan_shards(job_id, [(sid, member_ids(members)) for sid, members in plan])
        for shard_id, _ in plan:
            if shard_id in committed:
                # Committed to the dataset before a crash could record it: the manifest is
                # the truth, and the store's commit is idempotent.
                store.commit_shard(job_id, shard_id, ShardCounts.from_dict(committed[shard_id]))
    if on_progress:
        on_progress(progress)

    ray_started = time.monotonic()
    init_ray(workers, address)
    progress.ray_seconds = time.monotonic() - ray_started
    shard_task = ray.remote(
        name="process_shard",  # the task's and its worker process's name (ray::process_shard)
        num_cpus=1,
        max_calls=tasks_per_worker(params.spec.shard_size),
        max_retries=LOST_WORKER_RETRIES,
    )(_shard_task)
    params_ref = ray.put(params)
    # Workers label with the evaluator loaded and verified here, the one the dataset records,
    # handed over by Ray: loading it in each worker instead costs about 8 s a process, most of
    # it skops' import (which walks every scikit-learn module and so imports PyTorch). Boxed,
    # so each worker fetches it once (``fetch_once``), not for every task.
    decider_box = (ray.put(decider),)

    def submit(attempt: tuple[str, list[CorpusEntry], int]):
        shard_id, members, _ = attempt
        if store is not None:
            store.start_shard(job_id, shard_id)
        return shard_task.remote(shard_id, members, params_ref, str(out), cache_dir, decider_box)

    tasks = BoundedTasks(submit, default_in_flight(), timeout=task_timeout(params))
    for shard_id, members in plan:
        if shard_id not in committed:
            tasks.put((shard_id, members, 0))

    def stop() -> bool:
        if still_ours is not None and not still_ours():
            progress.lost_lease = True
            return True
        progress.cancelled = store is not None and store.job(job_id).cancel_requested
        return progress.cancelled

    watch = ClusterWatch(on_cluster_lost or _exit_lost(address)) if address else None
    with watch or contextlib.nullcontext():
        _collect(tasks, stop, progress, out, store, job_id, on_progress, address)
    # Nothing is in flight any more: a temporary shard left now belongs to a task whose
    # worker or node died after writing it (Ray ran the task again elsewhere).
    remove_stale_temps(out)
    return progress


def _exit_lost(address: str) -> Callable[[], None]:
    def exit_now() -> None:
        print(
            f"gmd: the Ray cluster at {address} stopped answering; exiting with "
            f"{CLUSTER_LOST_EXIT} so that this process is restarted and resumes",
            file=sys.stderr,
            flush=True,
        )
        os._exit(CLUSTER_LOST_EXIT)  # the driver's own thread may be stuck in Ray

    return exit_now


def _watched(results, address: str | None):
    """``results``, with a failure of a Ray call turned into ``ClusterLost`` when the
    cluster at ``address`` no longer answers (a task's own failure is a ``Finished``)."""
    try:
        yield from results
    except Exception as error:
        if address and not cluster_answers():
            raise ClusterLost(f"the Ray cluster at {address} stopped answering: {error}") from error
        raise


def _collect(tasks, stop, progress, out, store, job_id, on_progress, address) -> None:
    """Commit the job's shard tasks as they finish, retrying or failing the ones that
    failed, until none is left or ``stop`` says so."""
    for finished in _watched(tasks.finished(stop=stop), address):
        shard_id, members, attempt = finished.item
        if isinstance(finished.error, TaskTimedOut):  # an object stalled: a retry would too
            reason = f"shard task timed out: {finished.error}"
            progress.shards_failed.append({"shard_id": shard_id, "error": reason})
            if store is not None:
                store.fail_shard(job_id, shard_id, reason)
            continue
        if finished.error is not None:  # the task itself failed, not one of its objects
            if address and not cluster_answers():  # the cluster failed, not the task
                raise ClusterLost(f"the Ray cluster at {address} stopped answering")
            if attempt < ERROR_RETRIES:
                tasks.put((shard_id, members, attempt + 1), first=True)
            else:
                progress.shards_failed.append({"shard_id": shard_id, "error": str(finished.error)})
                if store is not None:
                    store.fail_shard(job_id, shard_id, str(finished.error))
            continue
        summary: ShardSummary = finished.value
        if commit_shard(out, shard_id, summary.temp_dir, summary.counts.to_dict()):
            progress.shards_committed += 1
        if store is not None:
            store.commit_shard(job_id, shard_id, summary.counts, summary.objects)
        progress.add(summary.counts)
        progress.task_seconds += summary.seconds
        progress.errors.extend(summary.failed)
        if on_progress:
            on_progress(progress)


class Lease:
    """A coordinator's hold on a running job, renewed from a background thread.

    While it is renewed no other coordinator takes the job over; when the coordinator dies,
    the lease runs out and another resumes the job. ``held()`` is False once a renewal
    found the job taken (this coordinator was too slow): the job then stops here.
    """

    def __init__(self, store: JobStore, job_id: str, coordinator: str, seconds: float):
        self.store, self.job_id, self.coordinator, self.seconds = (
            store,
            job_id,
            coordinator,
            seconds,
        )
        self._lost = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._renew, daemon=True, name="gmd-lease")

    def __enter__(self) -> Lease:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self._thread.join(timeout=10)

    def _renew(self) -> None:
        while not self._done.wait(self.seconds / 3):
            try:
                if not self.store.renew_lease(self.job_id, self.coordinator, self.seconds):
                    self._lost.set()
                    return
            except Exception:  # a store hiccup: try again at the next beat
                continue

    def held(self) -> bool:
        return not self._lost.is_set()

    def release(self) -> None:
        """Stop renewing and end the lease now (renewed for 0 s), so that another
        coordinator, or this one restarted, takes the job over at once."""
        self._done.set()
        with contextlib.suppress(Exception):  # the store is down too: the lease runs out
            self.store.renew_lease(self.job_id, self.coordinator, 0.0)

    def exit_cluster_lost(self, address: str) -> Callable[[], None]:
        """``run_job``'s ``on_cluster_lost``: release the lease, then exit."""

        def release_and_exit() -> None:
            self.release()
            _exit_lost(address)()

        return release_and_exit


def serve_jobs(
    store: JobStore,
    coordinator_id: str,
    workers: int | None = None,
    address: str | None = None,
    cache_dir: str | None = None,
    poll_seconds: float = 1.0,
    once: bool = False,
    data_root: Path | None = None,
    lease_seconds: float = 60.0,
) -> int:
    """The long-running coordinator: resume jobs whose coordinator died (their lease ran
    out), take queued ones in turn, and wait while another live coordinator holds a job.

    With ``once`` it returns when nothing is queued or running any more. ``data_root`` is
    where relative corpora and registered evaluators (``evaluators/``) are found. Returns
    the number of jobs it ran.
    """
    ran = 0
    while True:
        job = store.take_over(coordinator_id, lease_seconds) or store.claim_job(
            coordinator_id, lease_seconds
        )
        if job is None:
            if once and not store.active_jobs():
                return ran
            time.sleep(poll_seconds)
            continue
        with Lease(store, job.id, coordinator_id, lease_seconds) as lease:
            try:
                _run_stored(store, job, workers, address, cache_dir, data_root, lease)
            except ClusterLost:
                lease.release()  # not the job's fault: it resumes when the cluster is back
                raise
        ran += 1


def _run_stored(store: JobStore, job, workers, address, cache_dir, data_root, lease) -> None:
    registry = Path(data_root) / "evaluators" if data_root is not None else None
    try:
        params = stored_params(job.params)
        entries = job_corpus(job.corpus, data_root, params.spec.limit)
        progress = run_job(
            entries,
            job.dataset,
            params,
            workers,
            address,
            cache_dir,
            store=store,
            job_id=job.id,
            registry=registry,
            still_ours=lease.held,
            on_cluster_lost=lease.exit_cluster_lost(address) if address else None,
        )
    except ClusterLost:
        raise
    except Exception as error:  # a bad corpus or parameters fail the job, not the coordinator
        if address and not cluster_answers():  # unless the cluster went away (between jobs)
            raise ClusterLost(f"the Ray cluster at {address} stopped answering") from error
        store.finish_job(job.id, "failed", f"{type(error).__name__}: {error}")
        return
    if progress.lost_lease:
        return  # another coordinator took the job over and finishes it
    state, reason = progress.end_state()
    # A succeeded job's note (how many objects failed) goes into its final event only: its
    # error field stays for why a job did not succeed.
    error, note = (reason, None) if state != "succeeded" else (None, reason)
    store.finish_job(job.id, state, error, timings=progress.timings(), note=note)
