"""The REST API (``gmd serve``): jobs, their progress as Server-Sent Events, their shards for
download, and the served evaluator. Mounted under ``/v1``; ``/healthz`` and ``/metrics``
(Prometheus) at the root.

Mutating calls need ``Authorization: Bearer <token>`` (``GMD_API__TOKEN``) unless the
server runs in dev mode. Errors are JSON with a message, never a traceback. The job store
is the queue: the API writes jobs, a coordinator runs them.
"""

from __future__ import annotations

import asyncio
import json
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, JSONResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from fastapi.staticfiles import StaticFiles
from pydantic import AfterValidator, BaseModel, Field

from gmd.services.auth import require_token
from gmd.services.labelling import CandidateViews
from gmd.services.ratelimit import RateLimitMiddleware
from gmd.services.settings import Settings, get_settings
from gmd.services.store import FINISHED, JobStore
from gmd.services.web import WEB_DIR, Message, labelling, pages, previews

EVENT_POLL_SECONDS = 0.5


# -- schemas ----------------------------------------------------------------------------------


def _no_nul(value: str) -> str:
    # A NUL cannot be part of a file name; refused here, it never reaches the file system.
    if "\x00" in value:
        raise ValueError("must not contain a NUL character")
    return value


# Text that may become part of a path: corpus names, object ids, evaluator paths.
PathText = Annotated[str, AfterValidator(_no_nul)]


class JobCreate(BaseModel):
    corpus: PathText = Field(
        description="'demo', or a corpus directory under the server's data root"
    )
    limit: int | None = Field(default=None, ge=1, description="only the first N objects")
    grid_step: float = Field(default=0.005, gt=0, le=0.1, description="m between centres")
    angles: int = Field(default=20, ge=1, le=180)
    views: int = Field(default=5, ge=1, le=50)
    image_size: int = Field(default=600, ge=32, le=2048)
    shard_size: int = Field(default=4, ge=1, le=1000)
    gripper: PathText = "default"
    evaluator: PathText = Field(default="default", description="'default', 'provisional' or a path")
    seed: int = Field(default=0, ge=0, le=2**32 - 1)


class JobError(BaseModel):
    object_id: str
    error: str | None


class JobPublic(BaseModel):
    id: str
    state: str
    corpus: str
    objects_total: int
    objects_done: int
    objects_failed: int
    grasps: int
    positives: int
    objects_per_minute: float | None
    eta_seconds: float | None
    cancel_requested: bool
    error: str | None
    errors: list[JobError] = []
    created: str
    started: str | None
    finished: str | None


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


class EvaluateRequest(BaseModel):
    metrics: list[list[float | None]] = Field(
        description="one row of the 36 metrics per grasp, in registry order; null = unknown"
    )


class EvaluatePublic(BaseModel):
    label: list[int]
    stage: list[str]
    p_xgb: list[float | None]
    p_svm: list[float | None]


class Grasp(BaseModel):
    x: float
    y: float
    z: float
    phi: float


class GraspsEvaluate(BaseModel):
    corpus: PathText = Field(description="'demo', or a corpus under the data root (e.g. an upload)")
    object_id: PathText = Field(description="the object within the corpus, as in objects.parquet")
    grasps: list[Grasp] = Field(description="grasps in the prepared object's world frame")


class GraspsEvaluatePublic(EvaluatePublic):
    metrics: dict[str, list[float | None]]
    computed: dict[str, int] = Field(description="candidates each metric group was computed for")


class EvaluatorPublic(BaseModel):
    evaluator_id: str
    content_hash: str
    metric_names: list[str]
    thresholds: dict[str, float]
    report: dict[str, Any]


class CorpusPublic(BaseModel):
    corpus_id: str
    corpus: str = Field(description="the value to pass as a job's corpus")
    files: int
    bytes: int


# -- dependencies -----------------------------------------------------------------------------


def reject_nul(request: Request) -> None:
    """Path and query values become file names and database keys: no NUL characters."""
    values = [*request.path_params.values(), *request.query_params.values()]
    if any("\x00" in str(value) for value in values):
        raise HTTPException(400, "path and query values must not contain a NUL character")


def job_store(request: Request) -> JobStore:
    return request.app.state.store


def _iso(value) -> str | None:
    return value.isoformat() if value is not None else None


def _public(store: JobStore, job) -> JobPublic:
    rate = eta = None
    if job.started is not None and job.objects_done:
        end = job.finished or _utcnow_like(job.started)
        minutes = max((end - job.started).total_seconds() / 60, 1e-9)
        rate = job.objects_done / minutes
        eta = max(job.objects_total - job.objects_done, 0) / rate * 60
    errors = [JobError(object_id=o.object_id, error=o.error) for o in store.failed_objects(job.id)]
    return JobPublic(
        id=job.id,
        state=job.state,
        corpus=job.corpus,
        objects_total=job.objects_total,
        objects_done=job.objects_done,
        objects_failed=job.objects_failed,
        grasps=job.grasps,
        positives=job.positives,
        objects_per_minute=rate,
        eta_seconds=eta if job.state not in FINISHED else 0.0 if rate else None,
        cancel_requested=job.cancel_requested,
        error=job.error,
        errors=errors,
        created=_iso(job.created),
        started=_iso(job.started),
        finished=_iso(job.finished),
    )


def _utcnow_like(reference):
    import datetime

    now = datetime.datetime.now(datetime.UTC)
    return now if reference.tzinfo is not None else now.replace(tzinfo=None)


def _job_or_404(store: JobStore, job_id: str):
    job = store.job(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id}")
    return job


# -- routes -----------------------------------------------------------------------------------

jobs = APIRouter(prefix="/jobs", tags=["jobs"])
shards = APIRouter(prefix="/jobs", tags=["shards"])
evaluator = APIRouter(tags=["evaluator"])
corpora = APIRouter(prefix="/corpora", tags=["corpora"])


@corpora.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=CorpusPublic,
    dependencies=[Depends(require_token)],
    responses={400: {"model": Message}, 401: {"model": Message}, 413: {"model": Message}},
)
async def upload_corpus(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> CorpusPublic:
    """Upload a zip or tar of meshes (the request body); it becomes a corpus for jobs."""
    import uuid

    from gmd.services.uploads import UploadRejected, unpack

    limit = settings.api.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"uploads are limited to {limit} bytes")
    root = settings.data_root.resolve()
    uploads = root / "uploads"
    await asyncio.to_thread(uploads.mkdir, parents=True, exist_ok=True)
    temp = uploads / f"{uuid.uuid4().hex}.part"
    size = 0
    try:
        with open(temp, "wb") as out:
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:  # a body without (or with a false) length stops here
                    raise HTTPException(413, f"uploads are limited to {limit} bytes")
                await asyncio.to_thread(out.write, chunk)
        corpus_id, files, unpacked = await asyncio.to_thread(unpack, temp, root / "corpora", limit)
    except UploadRejected as error:
        raise HTTPException(400, str(error)) from error
    finally:
        temp.unlink(missing_ok=True)
    return CorpusPublic(
        corpus_id=corpus_id, corpus=f"corpora/{corpus_id}", files=files, bytes=unpacked
    )


@jobs.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={400: {"model": Message}, 401: {"model": Message}},
)
async def create_job(
    body: JobCreate,
    store: Annotated[JobStore, Depends(job_store)],
    settings: Annotated[Settings, Depends(get_settings)],
) -> JobPublic:
    """Queue a corpus job for the coordinator."""
    return await asyncio.to_thread(_create_job, body, store, settings)


def _create_job(body: JobCreate, store: JobStore, settings: Settings) -> JobPublic:
    import dataclasses
    import uuid

    from gmd.services.coordinator import describe_evaluator, submit_job
    from gmd.workers.gripper import PRESETS
    from gmd.workers.pipeline import JobParams
    from gmd.workers.rendering import CameraParams
    from gmd.workers.sampling import SamplingParams

    root = settings.data_root.resolve()
    if body.corpus == "demo":
        corpus = "demo"
    else:
        corpus_path = (root / body.corpus).resolve()
        if not corpus_path.is_relative_to(root):
            raise HTTPException(400, f"corpus {body.corpus!r} is outside the server's data root")
        if not corpus_path.exists():
            raise HTTPException(400, f"no corpus {body.corpus!r} under the data root")
        corpus = str(corpus_path)
    if body.gripper not in PRESETS:
        raise HTTPException(400, f"unknown gripper {body.gripper!r}; one of {', '.join(PRESETS)}")
    try:
        describe_evaluator(body.evaluator)
        params = JobParams(
            gripper=PRESETS[body.gripper],
            sampling=SamplingParams(grid_step=body.grid_step, n_angles=body.angles),
            camera=dataclasses.replace(
                CameraParams(), n_views=body.views, width=body.image_size, height=body.image_size
            ),
            seed=body.seed,
            shard_size=body.shard_size,
            evaluator=body.evaluator,
        )
        dataset = root / "datasets" / uuid.uuid4().hex
        job_id = submit_job(store, corpus, str(dataset), params, body.limit)
    except (ValueError, FileNotFoundError, LookupError) as error:
        raise HTTPException(400, str(error)) from error
    return _public(store, store.job(job_id))


@jobs.get("", response_model=JobsPublic)
async def list_jobs(
    store: Annotated[JobStore, Depends(job_store)],
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    # Bounded so that the database's 64-bit integers hold it.
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> JobsPublic:
    """Jobs, newest first."""
    rows = await asyncio.to_thread(store.jobs, limit, offset)
    data = [_public(store, job) for job in rows]
    return JobsPublic(data=data, count=len(data))


@jobs.get("/{job_id}", response_model=JobPublic, responses={404: {"model": Message}})
async def read_job(job_id: str, store: Annotated[JobStore, Depends(job_store)]) -> JobPublic:
    """A job's state and progress: objects done/failed/total, grasps, rate, ETA, errors."""
    job = await asyncio.to_thread(_job_or_404, store, job_id)
    return _public(store, job)


@jobs.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={404: {"model": Message}, 401: {"model": Message}},
)
async def cancel_job(job_id: str, store: Annotated[JobStore, Depends(job_store)]) -> JobPublic:
    """Ask for a job to stop; committed shards are kept."""
    job = await asyncio.to_thread(store.request_cancel, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return _public(store, job)


async def _events_start(
    job_id: str,
    store: Annotated[JobStore, Depends(job_store)],
    last_event_id: Annotated[str | None, Header()] = None,
) -> int:
    # Checked before the stream opens, so a bad request still gets its 4xx status.
    await asyncio.to_thread(_job_or_404, store, job_id)
    try:
        return int(last_event_id) if last_event_id else 0
    except ValueError as error:
        raise HTTPException(400, "Last-Event-ID must be an event id") from error


@jobs.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    responses={404: {"model": Message}, 400: {"model": Message}},
)
async def job_events(
    job_id: str,
    store: Annotated[JobStore, Depends(job_store)],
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


def _dataset_dir(store: JobStore, job_id: str) -> Path:
    return Path(_job_or_404(store, job_id).dataset)


@shards.get("/{job_id}/manifest", responses={404: {"model": Message}})
async def read_manifest(job_id: str, store: Annotated[JobStore, Depends(job_store)]) -> dict:
    """The dataset's manifest: committed shards with their counts and checksums."""
    path = await asyncio.to_thread(_dataset_dir, store, job_id)
    manifest = path / "manifest.json"
    if not manifest.is_file():
        raise HTTPException(404, "the job has not written its dataset yet")
    return json.loads(await asyncio.to_thread(manifest.read_text))


@shards.get("/{job_id}/shards/{shard_id}", responses={404: {"model": Message}})
async def list_shard_files(
    job_id: str, shard_id: str, store: Annotated[JobStore, Depends(job_store)]
) -> dict:
    """Every file of a committed shard with its size and sha256, for a verified download."""
    shard = await asyncio.to_thread(_committed_shard, store, job_id, shard_id)
    files = await asyncio.to_thread(_file_list, shard)
    return {"shard_id": shard_id, "files": files}


@shards.get("/{job_id}/shards/{shard_id}/{file_path:path}", responses={404: {"model": Message}})
async def download_shard_file(
    job_id: str, shard_id: str, file_path: str, store: Annotated[JobStore, Depends(job_store)]
):
    """One file of a committed shard; HTTP range requests let a download resume."""
    shard = await asyncio.to_thread(_committed_shard, store, job_id, shard_id)
    target = (shard / file_path).resolve()
    if not target.is_relative_to(shard) or not target.is_file():
        raise HTTPException(404, f"no file {file_path!r} in shard {shard_id}")
    digest = await asyncio.to_thread(_sha256, target)
    return FileResponse(target, headers={"X-Checksum-Sha256": digest})


@shards.post(
    "/{job_id}/shards/{shard_id}/requeue",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={401: {"model": Message}, 404: {"model": Message}},
)
async def requeue_shard(
    job_id: str, shard_id: str, store: Annotated[JobStore, Depends(job_store)]
) -> JobPublic:
    """Withdraw a shard from the dataset and queue it to be written again (after a failed
    checksum check); a finished job is queued again for a coordinator."""
    return await asyncio.to_thread(_requeue, store, job_id, shard_id)


def _requeue(store: JobStore, job_id: str, shard_id: str) -> JobPublic:
    from gmd.schema.writer import withdraw_shard

    root = _dataset_dir(store, job_id)
    if shard_id not in {shard.shard_id for shard in store.shards(job_id)}:
        raise HTTPException(404, f"job {job_id} has no shard {shard_id}")
    # The manifest first: were we to stop between the two, the shard is unlisted (never
    # served) and a second call finishes the job; the other order could re-admit it.
    withdraw_shard(root, shard_id)
    store.requeue_shard(job_id, shard_id)
    return _public(store, store.job(job_id))


def _committed_shard(store: JobStore, job_id: str, shard_id: str) -> Path:
    root = _dataset_dir(store, job_id)
    manifest = root / "manifest.json"
    committed = json.loads(manifest.read_text())["shards"] if manifest.is_file() else {}
    if shard_id not in committed:
        raise HTTPException(404, f"shard {shard_id} of job {job_id} is not committed")
    shard = (root / "shards" / shard_id).resolve()
    problems = _shard_problems(root, shard_id, shard)
    if problems:
        raise HTTPException(
            409,
            f"shard {shard_id} of job {job_id} failed its checksum check ({'; '.join(problems)}); "
            f"it is not served. Re-queue it: POST /v1/jobs/{job_id}/shards/{shard_id}/requeue",
        )
    return shard


_verified: dict[tuple, list[str]] = {}


def _shard_problems(root: Path, shard_id: str, shard: Path) -> list[str]:
    """The shard checked against its manifest checksums, again only when a file changed
    (size or modification time), so serving stays cheap."""
    from gmd.schema.writer import verify_shard

    files = sorted(shard.rglob("*")) if shard.is_dir() else []
    signature = (
        str(shard),
        (root / "manifest.json").stat().st_mtime_ns,
        tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files if p.is_file()),
    )
    if signature not in _verified:
        if len(_verified) > 4096:
            _verified.clear()
        _verified[signature] = verify_shard(root, shard_id)
    return _verified[signature]


def _file_list(shard: Path) -> list[dict[str, Any]]:
    return [
        {"path": p.relative_to(shard).as_posix(), "size": p.stat().st_size, "sha256": _sha256(p)}
        for p in sorted(shard.rglob("*"))
        if p.is_file()
    ]


def _sha256(path: Path) -> str:
    from gmd.schema.writer import sha256_file

    return sha256_file(path)


@evaluator.get("/evaluator", response_model=EvaluatorPublic)
async def read_evaluator(request: Request) -> EvaluatorPublic:
    """The evaluator this server serves."""
    served = request.app.state.evaluator
    return EvaluatorPublic(
        evaluator_id=served.evaluator_id,
        content_hash=served.content_hash,
        metric_names=list(_metric_names()),
        thresholds={"xgb": served.fine.xgb_threshold, "svm": served.fine.svm_threshold},
        report=served.report,
    )


@evaluator.post(
    "/evaluate",
    response_model=EvaluatePublic,
    dependencies=[Depends(require_token)],
    responses={400: {"model": Message}, 401: {"model": Message}},
)
async def evaluate(body: EvaluateRequest, request: Request) -> EvaluatePublic:
    """Label metric vectors with the served evaluator: probabilities, labels, deciding stage."""
    names = _metric_names()
    if not body.metrics:
        raise HTTPException(400, "send at least one metric vector")
    if any(len(row) != len(names) for row in body.metrics):
        raise HTTPException(400, f"every metric vector needs {len(names)} values, in order")
    if len(body.metrics) > 100_000:
        raise HTTPException(413, "at most 100,000 vectors per request")
    X = np.array([[np.nan if v is None else v for v in row] for row in body.metrics], float)
    if np.isinf(X).any():
        raise HTTPException(400, "metric values must be finite or null")
    decided = await asyncio.to_thread(request.app.state.evaluator.decide, X)

    def nullable(values):
        return [None if np.isnan(v) else float(v) for v in values]

    return EvaluatePublic(
        label=decided["label"].astype(int).tolist(),
        stage=[str(s) for s in decided["stage"]],
        p_xgb=nullable(decided["p_xgb"]),
        p_svm=nullable(decided["p_svm"]),
    )


@evaluator.post(
    "/evaluate/grasps",
    response_model=GraspsEvaluatePublic,
    dependencies=[Depends(require_token)],
    responses={400: {"model": Message}, 401: {"model": Message}, 404: {"model": Message}},
)
async def evaluate_grasps(
    body: GraspsEvaluate, request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> GraspsEvaluatePublic:
    """Grasps on one object: their metrics computed lazily, then both stages' labels."""
    if not 1 <= len(body.grasps) <= 10_000:
        raise HTTPException(400, "send 1 to 10,000 grasps")
    entry = await asyncio.to_thread(_corpus_entry, body.corpus, body.object_id, settings)
    # One physics world per process: requests that simulate take turns.
    async with request.app.state.physics_lock:
        result = await asyncio.to_thread(_evaluate_grasps, entry, body.grasps)
    return result


def _corpus_entry(corpus: str, object_id: str, settings: Settings):
    from gmd.workers.corpus import CorpusError, demo_corpus, discover_corpus

    try:
        if corpus == "demo":
            entries = demo_corpus()
        else:
            root = settings.data_root.resolve()
            path = (root / corpus).resolve()
            if not path.is_relative_to(root):
                raise HTTPException(400, f"corpus {corpus!r} is outside the server's data root")
            entries = discover_corpus(str(path))
    except (CorpusError, FileNotFoundError) as error:
        raise HTTPException(400, str(error)) from error
    for entry in entries:
        if entry.object_id == object_id:
            return entry
    raise HTTPException(404, f"no object {object_id!r} in corpus {corpus!r}")


def _evaluate_grasps(entry, grasps: list[Grasp]) -> GraspsEvaluatePublic:
    from gmd.workers.meshes import MeshRejected
    from gmd.workers.pipeline import JobParams, grasps_metrics, label_grasps

    centers = np.array([[g.x, g.y, g.z] for g in grasps], float)
    phis = np.array([g.phi for g in grasps], float)
    if not (np.isfinite(centers).all() and np.isfinite(phis).all()):
        raise HTTPException(400, "grasp poses must be finite")
    params = JobParams()
    try:
        store = grasps_metrics(entry, params, centers, phis)
    except MeshRejected as error:
        raise HTTPException(400, f"the object cannot be used: {error}") from error
    decided = label_grasps(store, params)

    def nullable(values):
        return [None if np.isnan(v) else float(v) for v in values]

    return GraspsEvaluatePublic(
        label=decided["label"].astype(int).tolist(),
        stage=[str(s) for s in decided["stage"]],
        p_xgb=nullable(decided["p_xgb"]),
        p_svm=nullable(decided["p_svm"]),
        metrics={name: nullable(values) for name, values in store.values.items()},
        computed=dict(store.computed),
    )


def _metric_names():
    from gmd.schema.metrics import METRIC_NAMES

    return METRIC_NAMES


# -- the application --------------------------------------------------------------------------


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API for ``settings`` (default: from the environment)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        active = settings or get_settings()
        store = JobStore(active.database_url)
        await asyncio.to_thread(store.migrate)
        from gmd.evaluator.model import Evaluator, default_evaluator_path

        app.state.store = store
        app.state.physics_lock = asyncio.Lock()
        app.state.evaluator = await asyncio.to_thread(Evaluator.load, default_evaluator_path())
        from gmd.services.uploads import remove_stale_uploads

        # What a crashed API process left half-written is removed, never used.
        await asyncio.to_thread(remove_stale_uploads, active.data_root.resolve())
        app.state.labelling_orders = {}
        app.state.candidate_views = CandidateViews(active.data_root)
        yield
        await asyncio.to_thread(app.state.candidate_views.close)
        store.engine.dispose()

    def operation_id(route) -> str:
        return route.name

    app = FastAPI(
        title="GMD Factory",
        version="0.1.0",
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
    )
    if settings is not None:
        app.dependency_overrides[get_settings] = lambda: settings
    api_settings = (settings or get_settings()).api
    app.add_middleware(
        RateLimitMiddleware, rate=api_settings.rate_limit, write_rate=api_settings.write_rate_limit
    )
    v1 = APIRouter(prefix="/v1", dependencies=[Depends(reject_nul)])
    for router in (jobs, shards, previews, corpora, evaluator, labelling):
        v1.include_router(router)
    app.include_router(v1)
    app.include_router(pages)
    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")

    @app.get("/healthz", tags=["health"])
    async def healthz(request: Request) -> dict:
        """Liveness and the store's reachability."""
        ok = await asyncio.to_thread(_store_ok, request.app.state.store)
        if not ok:
            raise HTTPException(503, "the job store is unreachable")
        return {"status": "ok"}

    @app.get("/metrics", tags=["health"], include_in_schema=False)
    async def metrics(request: Request):
        """Prometheus metrics: jobs by state and objects done."""
        from fastapi.responses import Response

        text = await asyncio.to_thread(_prometheus, request.app.state.store)
        return Response(text, media_type="text/plain; version=0.0.4")

    @app.exception_handler(Exception)
    async def unexpected(request: Request, error: Exception):
        # Never a traceback to the client; the server log keeps it.
        import logging

        logging.getLogger("gmd.api").exception("unhandled error on %s", request.url.path)
        return JSONResponse({"detail": "internal error; see the server log"}, status_code=500)

    return app


def _store_ok(store: JobStore) -> bool:
    try:
        store.jobs(limit=1)
        return True
    except Exception:
        return False


def _prometheus(store: JobStore) -> str:
    from prometheus_client import CollectorRegistry, Gauge, generate_latest

    registry = CollectorRegistry()
    by_state = Gauge("gmd_jobs", "jobs by state", ["state"], registry=registry)
    objects = Gauge("gmd_objects_done", "objects annotated over all jobs", registry=registry)
    counts: dict[str, int] = {}
    done = 0
    for job in store.jobs(limit=1000):
        counts[job.state] = counts.get(job.state, 0) + 1
        done += job.objects_done
    for state in ("queued", "running", "succeeded", "failed", "cancelled"):
        by_state.labels(state).set(counts.get(state, 0))
    objects.set(done)
    return generate_latest(registry).decode()
