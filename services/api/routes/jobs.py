"""``/v1/jobs``: queue a corpus job, list and read jobs, cancel one, follow its progress."""

from __future__ import annotations

import asyncio
import uuid
from typing import Annotated

from fastapi import APIRouter, Depends, Header, HTTPException, Query, status
from fastapi.sse import EventSourceResponse, ServerSentEvent

from gmd.services.api.deps import SettingsDep, StoreDep, require_token
from gmd.services.api.models import JobCreate, JobPublic, JobsPublic, Message
from gmd.services.coordinator import describe_evaluator, submit_job
from gmd.services.settings import Settings
from gmd.services.store import FINISHED, JobStore
from gmd.workers.corpus import CorpusError, locate_corpus
from gmd.workers.pipeline import JobParams

EVENT_POLL_SECONDS = 0.5

router = APIRouter(prefix="/jobs", tags=["jobs"])


def job_public(store: JobStore, job) -> JobPublic:
    """A stored job as clients see it, with its failed objects."""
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
    responses={400: {"model": Message}, 401: {"model": Message}},
)
async def create_job(body: JobCreate, store: StoreDep, settings: SettingsDep) -> JobPublic:
    """Queue a corpus job for the coordinator."""
    return await asyncio.to_thread(_create_job, body, store, settings)


def _create_job(body: JobCreate, store: JobStore, settings: Settings) -> JobPublic:
    try:
        corpus = locate_corpus(body.corpus, settings.data_root)
        params = JobParams.from_options(
            gripper=body.gripper,
            grid_step=body.grid_step,
            angles=body.angles,
            views=body.views,
            image_size=body.image_size,
            seed=body.seed,
            shard_size=body.shard_size,
            evaluator=body.evaluator,
        )
        describe_evaluator(body.evaluator)
        dataset = settings.data_root.resolve() / "datasets" / uuid.uuid4().hex
        job_id = submit_job(store, corpus, str(dataset), params, body.limit)
    except (CorpusError, ValueError, FileNotFoundError, LookupError) as error:
        raise HTTPException(400, str(error)) from error
    return job_public(store, store.job(job_id))


@router.get("", response_model=JobsPublic)
async def list_jobs(
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    # Bounded so that the database's 64-bit integers hold it.
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> JobsPublic:
    """Jobs, newest first."""
    rows = await asyncio.to_thread(store.jobs, limit, offset)
    data = [job_public(store, job) for job in rows]
    return JobsPublic(data=data, count=len(data))


@router.get("/{job_id}", response_model=JobPublic, responses={404: {"model": Message}})
async def read_job(job_id: str, store: StoreDep) -> JobPublic:
    """A job's state and progress: objects done/failed/total, grasps, rate, ETA, errors."""
    job = await asyncio.to_thread(job_or_404, store, job_id)
    return job_public(store, job)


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
    return job_public(store, job)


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


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    responses={404: {"model": Message}, 400: {"model": Message}},
)
async def job_events(
    job_id: str,
    store: StoreDep,
    after: Annotated[int, Depends(_events_start)],
):
    """Progress as Server-Sent Events; reconnect with Last-Event-ID to resume."""
    while True:
        events = await asyncio.to_thread(store.events, job_id, after)
        for item in events:
            after = item.id
            yield ServerSentEvent(data=item.data, event=item.kind, id=str(item.id))
        job = await asyncio.to_thread(store.job, job_id)
        if job.state in FINISHED and not events:
            return
        await asyncio.sleep(EVENT_POLL_SECONDS)
