"""``/v1/jobs``: queue a corpus job, list and read jobs, cancel one, follow its progress."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections import Counter
from typing import Annotated

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, status
from fastapi.sse import EventSourceResponse, ServerSentEvent

from gmd.schema.files import redact_paths
from gmd.services.api.deps import SettingsDep, StoreDep, require_token
from gmd.services.api.models import JobCreate, JobPublic, JobsPublic, Message
from gmd.services.jobs import job_evaluator, submit_job
from gmd.services.settings import Settings
from gmd.services.store import FINISHED, JobStore, QueueFull
from gmd.workers.corpus import CorpusError, locate_corpus, open_corpus
from gmd.workers.job import JobSpec
from gmd.workers.params import JobParams
from gmd.workers.scene_draws import scene_count

EVENT_POLL_SECONDS = 0.5

router = APIRouter(prefix="/jobs", tags=["jobs"])


def job_public(store: JobStore, job) -> JobPublic:
    """A stored job as clients see it, with its failed objects (a query: call it from a
    worker thread, never on the event loop)."""
    return JobPublic.of(job, store.failed_objects(job.id))


def job_or_404(store: JobStore, job_id: str):
    job = store.job(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id}")
    return job


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={400: {"model": Message}, 401: {"model": Message}, 429: {"model": Message}},
)
async def create_job(
    body: JobCreate, request: Request, store: StoreDep, settings: SettingsDep
) -> JobPublic:
    """Queue a corpus job for the coordinator."""
    client = (request.client.host if request.client else None) or "unknown"
    return await asyncio.to_thread(_create_job, body, store, settings, client)


def _create_job(body: JobCreate, store: JobStore, settings: Settings, client: str) -> JobPublic:
    budget = settings.api.jobs
    if body.grid_step < budget.min_grid_step:
        raise HTTPException(400, f"grid_step must be at least {budget.min_grid_step} m")
    if body.views * body.image_size**2 > budget.max_pixels_per_object:
        raise HTTPException(
            400,
            f"views x image_size² is {body.views * body.image_size**2} pixels per object; "
            f"at most {budget.max_pixels_per_object}",
        )
    if body.shard_size > budget.max_shard_size:
        raise HTTPException(400, f"shard_size must be at most {budget.max_shard_size}")
    if store.active_jobs(client) >= budget.max_queued_per_client:
        raise HTTPException(
            429, f"at most {budget.max_queued_per_client} queued or running jobs per client"
        )
    root = settings.data_root.resolve()
    try:
        locate_corpus(body.corpus, root)
        params = JobParams(JobSpec.parse(body.model_dump(exclude={"corpus"})))
        # Loaded and verified now, so that a job naming a missing or broken evaluator is
        # refused here rather than failing in the coordinator.
        job_evaluator(params, root / "evaluators")
        entries = open_corpus(body.corpus, root)
        wanted = len(entries) if body.limit is None else min(body.limit, len(entries))
        if wanted > budget.max_objects:
            raise ValueError(
                f"the corpus has {len(entries)} objects; a job may take at most "
                f"{budget.max_objects} (set limit)"
            )
        if params.spec.scene_range:  # each scene's objects count, before any is drawn
            most = scene_count(wanted, params.spec) * params.spec.scene_range[1]
            if most > budget.max_objects:
                raise ValueError(
                    f"the job's scenes may hold up to {most} objects; a job may take at most "
                    f"{budget.max_objects} (set scenes or scene_objects)"
                )
        dataset = root / "datasets" / uuid.uuid4().hex
        # The corpus is stored by its name under the data root, as the client gave it.
        job_id = submit_job(
            store,
            body.corpus,
            str(dataset),
            params,
            root,
            submitter=client,
            max_active=budget.max_queued_per_client,
        )
    except QueueFull as error:  # the check above raced another submit; this one is atomic
        raise HTTPException(429, str(error)) from error
    except (CorpusError, ValueError, FileNotFoundError, LookupError) as error:
        raise HTTPException(400, redact_paths(str(error))) from error
    return job_public(store, store.job(job_id))


@router.get("", response_model=JobsPublic)
async def list_jobs(
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    # Bounded so that the database's 64-bit integers hold it.
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> JobsPublic:
    """Jobs, newest first."""

    def listed() -> list[JobPublic]:
        return [job_public(store, job) for job in store.jobs(limit, offset)]

    data = await asyncio.to_thread(listed)
    return JobsPublic(data=data, count=len(data))


@router.get("/{job_id}", response_model=JobPublic, responses={404: {"model": Message}})
async def read_job(job_id: str, store: StoreDep) -> JobPublic:
    """A job's state and progress: objects done/failed/total, grasps, rate, ETA, errors."""
    return await asyncio.to_thread(lambda: job_public(store, job_or_404(store, job_id)))


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={404: {"model": Message}, 401: {"model": Message}},
)
async def cancel_job(job_id: str, store: StoreDep) -> JobPublic:
    """Ask for a job to stop; committed shards are kept."""
    job = await asyncio.to_thread(store.request_cancel, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return await asyncio.to_thread(job_public, store, job)


async def _events_start(
    job_id: str,
    store: StoreDep,
    last_event_id: Annotated[str | None, Header()] = None,
) -> int:
    # Checked before the stream opens, so a bad request still gets its 4xx status.
    await asyncio.to_thread(job_or_404, store, job_id)
    try:
        return int(last_event_id) if last_event_id else 0
    except ValueError as error:
        raise HTTPException(400, "Last-Event-ID must be an event id") from error


async def _stream_slot(request: Request, settings: SettingsDep):
    """Hold one of the limited stream slots (per client and in all) while the stream lasts."""
    api = settings.api
    streams: Counter = request.app.state.streams
    client = (request.client.host if request.client else None) or "unknown"
    if sum(streams.values()) >= api.max_streams:
        raise HTTPException(429, f"the server has {api.max_streams} event streams open")
    if streams[client] >= api.max_streams_per_client:
        raise HTTPException(
            429, f"at most {api.max_streams_per_client} event streams open per client"
        )
    streams[client] += 1
    try:
        yield
    finally:
        streams[client] -= 1
        if streams[client] <= 0:
            del streams[client]


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    dependencies=[Depends(_stream_slot)],
    responses={404: {"model": Message}, 400: {"model": Message}, 429: {"model": Message}},
)
async def job_events(
    job_id: str,
    store: StoreDep,
    settings: SettingsDep,
    after: Annotated[int, Depends(_events_start)],
):
    """Progress as Server-Sent Events; reconnect with Last-Event-ID to resume. A stream
    ends when its job finishes, or after a quiet spell (``GMD_API__STREAM_IDLE_SECONDS``)."""
    quiet_since = time.monotonic()
    while True:
        events = await asyncio.to_thread(store.events, job_id, after)
        for item in events:
            after = item.id
            yield ServerSentEvent(data=item.data, event=item.kind, id=str(item.id))
        if events:
            quiet_since = time.monotonic()
        job = await asyncio.to_thread(store.job, job_id)
        if job.state in FINISHED and not events:
            return
        if time.monotonic() - quiet_since > settings.api.stream_idle_seconds:
            return
        await asyncio.sleep(EVENT_POLL_SECONDS)
