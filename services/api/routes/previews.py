"""``/v1/jobs/{id}/previews``: sample annotated images of a job's committed shards, as PNG."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response

from gmd.schema.drawing import draw_record
from gmd.schema.reader import Dataset, open_dataset
from gmd.services.api.deps import require_token
from gmd.services.api.models import Message, PreviewPublic, PreviewsPublic

PNG = {200: {"content": {"image/png": {}}}}

router = APIRouter(prefix="/jobs", tags=["shards"])


def _dataset(request: Request, job_id: str) -> Dataset | None:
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


@router.get(
    "/{job_id}/previews", response_model=PreviewsPublic, responses={404: {"model": Message}}
)
async def list_previews(
    job_id: str, request: Request, limit: Annotated[int, Query(ge=1, le=100)] = 8
) -> PreviewsPublic:
    """Sample annotated images of a job: one per committed shard, up to ``limit``."""
    return await asyncio.to_thread(_previews, request, job_id, limit)


def _preview_png(request: Request, job_id: str, shard_id: str, image_id: int) -> bytes:
    dataset = _dataset(request, job_id)
    if dataset is None or shard_id not in dataset.shard_ids:
        raise HTTPException(404, f"shard {shard_id} of job {job_id} is not committed")
    images = dataset.shard_images(shard_id)
    if not 0 <= image_id < len(images):
        raise HTTPException(404, f"shard {shard_id} has no image {image_id}")
    buffer = io.BytesIO()
    draw_record(images.record(image_id)).save(buffer, format="PNG")
    return buffer.getvalue()


@router.get(
    "/{job_id}/previews/{shard_id}/{image_id}.png",
    response_class=Response,
    # Drawing reads and renders a shard's image: for token holders, not for anyone.
    dependencies=[Depends(require_token)],
    responses={**PNG, 401: {"model": Message}, 404: {"model": Message}},
)
async def read_preview(job_id: str, shard_id: str, image_id: int, request: Request) -> Response:
    """One image of a committed shard with its grasps drawn (positives green); needs the
    token."""
    png = await asyncio.to_thread(_preview_png, request, job_id, shard_id, image_id)
    return Response(png, media_type="image/png")
