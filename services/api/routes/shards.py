"""``/v1/jobs/{id}/manifest`` and ``/shards``: a job's committed shards, listed with their
checksums and downloaded file by file (resumable), and a damaged shard queued again.

A shard is served only when it matches its manifest checksums: checked on first serve and
again whenever one of its files or the manifest changed.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi.responses import FileResponse

from gmd.schema.files import sha256_file
from gmd.schema.writer import verify_shard, withdraw_shard
from gmd.services.api.deps import StoreDep, require_token
from gmd.services.api.models import JobPublic, Message
from gmd.services.api.routes.jobs import job_or_404, job_public
from gmd.services.store import JobStore

router = APIRouter(prefix="/jobs", tags=["shards"])


def _dataset_dir(store: JobStore, job_id: str) -> Path:
    return Path(job_or_404(store, job_id).dataset)


@router.get("/{job_id}/manifest", responses={404: {"model": Message}})
async def read_manifest(job_id: str, store: StoreDep) -> dict:
    """The dataset's manifest: committed shards with their counts and checksums."""
    path = await asyncio.to_thread(_dataset_dir, store, job_id)
    manifest = path / "manifest.json"
    if not manifest.is_file():
        raise HTTPException(404, "the job has not written its dataset yet")
    return json.loads(await asyncio.to_thread(manifest.read_text))


@router.get("/{job_id}/shards/{shard_id}", responses={404: {"model": Message}})
async def list_shard_files(job_id: str, shard_id: str, store: StoreDep) -> dict:
    """Every file of a committed shard with its size and sha256, for a verified download."""
    shard = await asyncio.to_thread(_committed_shard, store, job_id, shard_id)
    files = await asyncio.to_thread(_file_list, shard)
    return {"shard_id": shard_id, "files": files}


@router.get("/{job_id}/shards/{shard_id}/{file_path:path}", responses={404: {"model": Message}})
async def download_shard_file(job_id: str, shard_id: str, file_path: str, store: StoreDep):
    """One file of a committed shard; HTTP range requests let a download resume."""
    shard = await asyncio.to_thread(_committed_shard, store, job_id, shard_id)
    target = (shard / file_path).resolve()
    if not target.is_relative_to(shard) or not target.is_file():
        raise HTTPException(404, f"no file {file_path!r} in shard {shard_id}")
    digest = await asyncio.to_thread(sha256_file, target)
    return FileResponse(target, headers={"X-Checksum-Sha256": digest})


@router.post(
    "/{job_id}/shards/{shard_id}/requeue",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    dependencies=[Depends(require_token)],
    responses={401: {"model": Message}, 404: {"model": Message}},
)
async def requeue_shard(job_id: str, shard_id: str, store: StoreDep) -> JobPublic:
    """Withdraw a shard from the dataset and queue it to be written again (after a failed
    checksum check); a finished job is queued again for a coordinator."""
    return await asyncio.to_thread(_requeue, store, job_id, shard_id)


def _requeue(store: JobStore, job_id: str, shard_id: str) -> JobPublic:
    root = _dataset_dir(store, job_id)
    if shard_id not in {shard.shard_id for shard in store.shards(job_id)}:
        raise HTTPException(404, f"job {job_id} has no shard {shard_id}")
    # The manifest first: were we to stop between the two, the shard is unlisted (never
    # served) and a second call finishes the job; the other order could re-admit it.
    withdraw_shard(root, shard_id)
    store.requeue_shard(job_id, shard_id)
    return job_public(store, store.job(job_id))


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
        {
            "path": p.relative_to(shard).as_posix(),
            "size": p.stat().st_size,
            "sha256": sha256_file(p),
        }
        for p in sorted(shard.rglob("*"))
        if p.is_file()
    ]
