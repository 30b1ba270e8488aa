"""``gmd pull``: download a job's committed shards from the API into a local dataset.

Each shard is fetched file by file into a hidden ``.pull-<shard>`` folder; a file that is
already there is kept when its sha256 matches, and a partial one is resumed with an HTTP
range request. A shard becomes visible (renamed into ``shards/``) only when all its files
match the server's checksums and the shard matches its manifest entry; the local manifest
lists only such shards, so an interrupted pull never leaves a dataset that lies.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import httpx

from gmd.schema.files import atomic_write_json, sha256_file
from gmd.schema.writer import shard_checksums


class PullError(RuntimeError):
    """The server refused or the data did not verify."""


def _get(client, url: str, **kwargs):
    response = client.get(url, **kwargs)
    if response.status_code >= 400:
        try:
            detail = response.json().get("detail")
        except ValueError:
            detail = response.text[:200]
        raise PullError(f"GET {url}: {response.status_code} {detail}")
    return response


def _fetch(client, url: str, target: Path, size: int, sha256: str) -> int:
    """Make ``target`` the server's file; returns the bytes transferred."""
    if target.exists() and target.stat().st_size == size and sha256_file(target) == sha256:
        return 0
    target.parent.mkdir(parents=True, exist_ok=True)
    have = target.stat().st_size if target.exists() else 0
    if have >= size:  # longer than it should be, or a full file that does not match
        target.unlink()
        have = 0
    headers = {"Range": f"bytes={have}-"} if have else {}
    response = _get(client, url, headers=headers)
    mode = "ab" if have and response.status_code == 206 else "wb"
    with open(target, mode) as out:
        out.write(response.content)
    if sha256_file(target) != sha256:
        target.unlink()
        raise PullError(f"{url} does not match its checksum; run the pull again")
    return len(response.content)


def pull(api_url: str, job_id: str, out: str | os.PathLike, client=None) -> dict[str, Any]:
    """Download every committed shard of ``job_id`` into the dataset folder ``out``."""
    own = client is None
    client = client or httpx.Client(base_url=api_url.rstrip("/"), timeout=120)
    out = Path(out)
    shards_dir = out / "shards"
    shards_dir.mkdir(parents=True, exist_ok=True)
    transferred = 0
    try:
        manifest = _get(client, f"/v1/jobs/{job_id}/manifest").json()
        complete = {}
        for shard_id, entry in sorted(manifest["shards"].items()):
            final = shards_dir / shard_id
            if final.exists() and shard_checksums(final) == entry["sha256"]:
                complete[shard_id] = entry
                continue
            work = shards_dir / f".pull-{shard_id}"
            listing = _get(client, f"/v1/jobs/{job_id}/shards/{shard_id}").json()["files"]
            for item in listing:
                url = f"/v1/jobs/{job_id}/shards/{shard_id}/{item['path']}"
                transferred += _fetch(
                    client, url, work / item["path"], item["size"], item["sha256"]
                )
            if shard_checksums(work) != entry["sha256"]:
                raise PullError(f"shard {shard_id} does not match the job's manifest")
            if final.exists():
                shutil.rmtree(final)
            os.rename(work, final)
            complete[shard_id] = entry
    finally:
        if own:
            client.close()
    atomic_write_json(out / "manifest.json", {**manifest, "shards": complete})
    return {"dataset": str(out.resolve()), "shards": len(complete), "bytes": transferred}
