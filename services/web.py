"""The API's web side: the dashboard and labelling pages, the annotated previews the
dashboard shows, and the labelling routes (``/v1/labelling``) the labelling page calls.

Pages are static HTML and JavaScript from ``services/web/``; they read the public JSON
routes and the SSE stream, and send the bearer token the user types in (kept in the
browser's session storage) on mutating calls.
"""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from fastapi.responses import FileResponse, RedirectResponse
from pydantic import BaseModel, Field

from gmd.services.auth import require_token
from gmd.services.labelling import (
    CandidatePool,
    PoolError,
    decided_candidates,
    export_expert_set,
    labelling_order,
    load_pool,
    next_candidate,
    pool_paths,
)
from gmd.services.settings import Settings, get_settings
from gmd.services.store import JobStore

WEB_DIR = Path(__file__).with_name("web")
PNG = {200: {"content": {"image/png": {}}}}


class Message(BaseModel):
    """An error: what went wrong, for a person to read."""

    detail: str


# -- previews of a job's images ---------------------------------------------------------------


class PreviewPublic(BaseModel):
    shard_id: str
    image_id: int
    object_id: str
    url: str


class PreviewsPublic(BaseModel):
    data: list[PreviewPublic]
    count: int


previews = APIRouter(prefix="/jobs", tags=["shards"])


def _dataset(request: Request, job_id: str):
    from gmd.schema import open_dataset

    job = request.app.state.store.job(job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    if not (Path(job.dataset) / "manifest.json").is_file():
        return None
    return open_dataset(job.dataset)


def _previews(request: Request, job_id: str, limit: int) -> PreviewsPublic:
    dataset = _dataset(request, job_id)
    data = []
    for shard_id in dataset.shard_ids[:limit] if dataset else []:
        # One image per shard (its first with grasps), so samples span the corpus.
        table = dataset.grasps(shard_id)
        if not table.num_rows:
            continue
        image_id = int(table.column("image_id").to_numpy().min())
        object_id = table.column("object_id")[0].as_py()
        url = f"/v1/jobs/{job_id}/previews/{shard_id}/{image_id}.png"
        data.append(
            PreviewPublic(shard_id=shard_id, image_id=image_id, object_id=object_id, url=url)
        )
    return PreviewsPublic(data=data, count=len(data))


@previews.get(
    "/{job_id}/previews", response_model=PreviewsPublic, responses={404: {"model": Message}}
)
async def list_previews(
    job_id: str, request: Request, limit: Annotated[int, Query(ge=1, le=100)] = 8
) -> PreviewsPublic:
    """Sample annotated images of a job: one per committed shard, up to ``limit``."""
    return await asyncio.to_thread(_previews, request, job_id, limit)


def _preview_png(request: Request, job_id: str, shard_id: str, image_id: int) -> bytes:
    from gmd.schema.preview import draw_record
    from gmd.schema.reader import ImageRecord

    dataset = _dataset(request, job_id)
    if dataset is None or shard_id not in dataset.shard_ids:
        raise HTTPException(404, f"shard {shard_id} of job {job_id} is not committed")
    group = dataset.images_group(shard_id)
    if not 0 <= image_id < group["depth"].shape[0]:
        raise HTTPException(404, f"shard {shard_id} has no image {image_id}")
    grasps = dataset.grasps(shard_id)
    rows = grasps.filter(grasps.column("image_id").to_numpy() == image_id)
    objects = dataset.objects(shard_id).column("object_id").to_pylist()
    record = ImageRecord(
        shard_id=shard_id,
        image_id=image_id,
        object_id=objects[int(group["object_index"][image_id])],
        depth=group["depth"][image_id],
        intrinsics=group["intrinsics"][image_id],
        extrinsics=group["extrinsics"][image_id],
        grasps=rows,
    )
    buffer = io.BytesIO()
    draw_record(record).save(buffer, format="PNG")
    return buffer.getvalue()


@previews.get(
    "/{job_id}/previews/{shard_id}/{image_id}.png",
    response_class=Response,
    responses={**PNG, 404: {"model": Message}},
)
async def read_preview(job_id: str, shard_id: str, image_id: int, request: Request) -> Response:
    """One image of a committed shard with its grasps drawn (positives green)."""
    png = await asyncio.to_thread(_preview_png, request, job_id, shard_id, image_id)
    return Response(png, media_type="image/png")


# -- labelling --------------------------------------------------------------------------------


class PoolPublic(BaseModel):
    name: str
    candidates: int
    labelled: int
    order: str = Field(description="'uncertainty' (evaluator least sure first) or 'stratified'")


class PoolsPublic(BaseModel):
    data: list[PoolPublic]
    count: int


class ProgressPublic(BaseModel):
    labelled: int = Field(description="candidates accepted or rejected by anyone")
    total: int
    mine: int = Field(description="labels this annotator gave, skips included")


class CandidatePublic(BaseModel):
    pool: str
    candidate: int
    object_id: str
    x: float
    y: float
    z: float
    phi: float
    grasp_width: float | None
    margin: float | None = Field(description="evaluator's distance to its decision, if any")
    views: dict[str, str]


class NextPublic(BaseModel):
    candidate: CandidatePublic | None = Field(description="null when the pool is done")
    progress: ProgressPublic
    order: str


# A name shown on the page and stored with each label: letters, digits and . @ + - space.
AnnotatorName = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[\w.@+\- ]+$")]


class LabelCreate(BaseModel):
    candidate: int = Field(ge=0)
    decision: Literal["accept", "reject", "skip"]
    annotator: AnnotatorName


class Annotator(BaseModel):
    annotator: AnnotatorName


class LabelPublic(BaseModel):
    id: int
    pool: str
    candidate: int
    object_id: str
    decision: str
    annotator: str
    created: str


class LabelsPublic(BaseModel):
    data: list[LabelPublic]
    count: int


labelling = APIRouter(prefix="/labelling", tags=["labelling"])


def _pool(name: str, settings: Settings) -> CandidatePool:
    try:
        return load_pool(name, settings.data_root)
    except PoolError as error:
        raise HTTPException(404, str(error)) from None
    except ValueError as error:  # an unreadable pool file
        raise HTTPException(400, str(error)) from None


def _order(request: Request, pool: CandidatePool):
    cache = request.app.state.labelling_orders
    evaluator = request.app.state.evaluator
    key = (pool.content_hash, id(evaluator))
    if key not in cache:
        cache[key] = labelling_order(pool, evaluator)
    return cache[key]


def _label_public(label) -> LabelPublic:
    return LabelPublic(
        id=label.id,
        pool=label.pool,
        candidate=label.candidate,
        object_id=label.object_id,
        decision=label.decision,
        annotator=label.annotator,
        created=label.created.isoformat(),
    )


def _candidate_public(pool: CandidatePool, candidate: int, margin) -> CandidatePublic:
    row = pool.row(candidate)
    width = row.get("grasp_width")
    base = f"/v1/labelling/pools/{pool.name}/candidates/{candidate}"
    return CandidatePublic(
        pool=pool.name,
        candidate=candidate,
        object_id=row["object_id"],
        x=row["x"],
        y=row["y"],
        z=row["z"],
        phi=row["phi"],
        grasp_width=width if width is not None and np.isfinite(width) else None,
        margin=None if margin is None else float(margin[candidate]),
        views={"oblique": f"{base}/oblique.png", "top": f"{base}/top.png"},
    )


def _pools(request: Request, settings: Settings) -> PoolsPublic:
    store: JobStore = request.app.state.store
    data = []
    for name in pool_paths(settings.data_root):
        pool = _pool(name, settings)
        _, order, _ = _order(request, pool)
        labelled = len(decided_candidates(store.labels(name)))
        data.append(PoolPublic(name=name, candidates=len(pool), labelled=labelled, order=order))
    return PoolsPublic(data=data, count=len(data))


@labelling.get("/pools", response_model=PoolsPublic)
async def list_pools(
    request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> PoolsPublic:
    """The candidate pools on offer, with how many candidates are labelled."""
    return await asyncio.to_thread(_pools, request, settings)


def _next(request: Request, settings: Settings, name: str, annotator: str) -> NextPublic:
    pool = _pool(name, settings)
    order, method, margin = _order(request, pool)
    labels = request.app.state.store.labels(name)
    candidate = next_candidate(order, labels, annotator)
    progress = ProgressPublic(
        labelled=len(decided_candidates(labels)),
        total=len(pool),
        mine=sum(lb.annotator == annotator for lb in labels),
    )
    public = None if candidate is None else _candidate_public(pool, candidate, margin)
    return NextPublic(candidate=public, progress=progress, order=method)


@labelling.get("/pools/{pool}/next", response_model=NextPublic, responses={404: {"model": Message}})
async def next_to_label(
    pool: str,
    request: Request,
    settings: Annotated[Settings, Depends(get_settings)],
    annotator: Annotated[str, Query(min_length=1, max_length=128)],
) -> NextPublic:
    """The next candidate for an annotator: where the evaluator is least sure, not yet
    labelled by anyone and not skipped by this annotator."""
    return await asyncio.to_thread(_next, request, settings, pool, annotator)


@labelling.get(
    "/pools/{pool}/candidates/{candidate}/{view}.png",
    response_class=Response,
    responses={**PNG, 404: {"model": Message}},
)
async def read_candidate_view(
    pool: str,
    candidate: int,
    view: Literal["oblique", "top"],
    request: Request,
    settings: Annotated[Settings, Depends(get_settings)],
) -> Response:
    """The object with the candidate's open jaws (blue) and contact line (green) drawn."""
    loaded = await asyncio.to_thread(_pool, pool, settings)
    views = request.app.state.candidate_views
    try:
        png = await asyncio.get_running_loop().run_in_executor(
            views.executor, views.picture, loaded, candidate, view
        )
    except PoolError as error:
        raise HTTPException(404, str(error)) from None
    return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})


def _add_label(request: Request, settings: Settings, name: str, body: LabelCreate) -> LabelPublic:
    pool = _pool(name, settings)
    try:
        row = pool.row(body.candidate)
    except PoolError as error:
        raise HTTPException(404, str(error)) from None
    label = request.app.state.store.add_label(
        name,
        body.candidate,
        pool.key(body.candidate),
        row["object_id"],
        body.decision,
        body.annotator,
    )
    return _label_public(label)


@labelling.post(
    "/pools/{pool}/labels",
    status_code=status.HTTP_201_CREATED,
    response_model=LabelPublic,
    dependencies=[Depends(require_token)],
    responses={401: {"model": Message}, 404: {"model": Message}},
)
async def create_label(
    pool: str,
    body: LabelCreate,
    request: Request,
    settings: Annotated[Settings, Depends(get_settings)],
) -> LabelPublic:
    """Record an annotator's accept, reject or skip of a candidate."""
    return await asyncio.to_thread(_add_label, request, settings, pool, body)


@labelling.get(
    "/pools/{pool}/labels", response_model=LabelsPublic, responses={404: {"model": Message}}
)
async def list_labels(
    pool: str,
    request: Request,
    settings: Annotated[Settings, Depends(get_settings)],
    annotator: Annotated[str | None, Query(max_length=128)] = None,
) -> LabelsPublic:
    """A pool's labels in the order given, of one annotator or all."""
    await asyncio.to_thread(_pool, pool, settings)
    labels = await asyncio.to_thread(request.app.state.store.labels, pool, annotator)
    data = [_label_public(label) for label in labels]
    return LabelsPublic(data=data, count=len(data))


@labelling.post(
    "/pools/{pool}/undo",
    response_model=LabelPublic,
    dependencies=[Depends(require_token)],
    responses={401: {"model": Message}, 404: {"model": Message}},
)
async def undo_label(
    pool: str,
    body: Annotator,
    request: Request,
    settings: Annotated[Settings, Depends(get_settings)],
) -> LabelPublic:
    """Take back the annotator's latest label in the pool; returns what was removed."""
    await asyncio.to_thread(_pool, pool, settings)
    label = await asyncio.to_thread(request.app.state.store.undo_label, pool, body.annotator)
    if label is None:
        raise HTTPException(404, f"{body.annotator} has no label in pool {pool} to undo")
    return _label_public(label)


def _expert_set(request: Request, settings: Settings, name: str) -> bytes:
    import pyarrow.parquet as pq

    pool = _pool(name, settings)
    try:
        table = export_expert_set(pool, request.app.state.store.labels(name))
    except PoolError as error:
        raise HTTPException(409, str(error)) from None
    if not table.num_rows:
        raise HTTPException(404, f"pool {name} has no accepted or rejected candidates yet")
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    return buffer.getvalue()


@labelling.get(
    "/pools/{pool}/expert-set",
    response_class=Response,
    responses={
        200: {"content": {"application/vnd.apache.parquet": {}}},
        404: {"model": Message},
        409: {"model": Message},
    },
)
async def download_expert_set(
    pool: str, request: Request, settings: Annotated[Settings, Depends(get_settings)]
) -> Response:
    """The pool's labels as an expert-set Parquet file, which `gmd train-evaluator` takes."""
    data = await asyncio.to_thread(_expert_set, request, settings, pool)
    disposition = f'attachment; filename="{pool}-expert-set.parquet"'
    return Response(
        data,
        media_type="application/vnd.apache.parquet",
        headers={"Content-Disposition": disposition},
    )


# -- pages ------------------------------------------------------------------------------------

pages = APIRouter(include_in_schema=False)


@pages.get("/")
async def home() -> RedirectResponse:
    return RedirectResponse("/dashboard")


@pages.get("/dashboard")
async def dashboard() -> FileResponse:
    return FileResponse(WEB_DIR / "dashboard.html")


@pages.get("/label")
async def label_page() -> FileResponse:
    return FileResponse(WEB_DIR / "label.html")
