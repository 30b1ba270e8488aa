"""Write a shard to a temporary place, then commit it: atomic rename plus manifest entry.

The manifest is the truth. A shard directory that is not listed in it does not exist for a
reader, so a crash at any point leaves either no shard or a whole one, and a shard that is
committed twice (a retried task) appears once.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gmd.schema.files import atomic_write_json, sha256_file, sha256_tree
from gmd.schema.tables import GRASPS_SCHEMA, OBJECTS_SCHEMA, SCHEMA_VERSION

MANIFEST = "manifest.json"
SHARDS = "shards"
TEMP_PREFIX = ".tmp-"


SHARD_FILES = ("images.zarr", "grasps.parquet", "objects.parquet")


def _checksum(path: Path) -> str:
    return sha256_tree(path) if path.is_dir() else sha256_file(path)


def shard_checksums(shard_dir: Path) -> dict[str, str]:
    """sha256 of each file of a shard, the zarr store hashed as one tree."""
    return {name: _checksum(shard_dir / name) for name in SHARD_FILES}


@contextlib.contextmanager
def _manifest_lock(root: Path) -> Iterator[None]:
    # Several committers (coordinators, retried drivers) may share one dataset directory.
    with open(root / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def read_manifest(root: Path) -> dict[str, Any]:
    with open(Path(root) / MANIFEST) as handle:
        return json.load(handle)


def create_dataset(
    root: str | os.PathLike, job: dict[str, Any], gripper: dict[str, Any], evaluator: dict[str, Any]
) -> dict[str, Any]:
    """Create the dataset directory and its manifest, or return the existing manifest.

    An existing dataset is reused only when its job parameters are the same, so that a
    resumed run adds the missing shards and never mixes two different jobs.
    """
    root = Path(root)
    (root / SHARDS).mkdir(parents=True, exist_ok=True)
    with _manifest_lock(root):
        if (root / MANIFEST).exists():
            manifest = read_manifest(root)
            if manifest.get("job") != job or manifest.get("gripper") != gripper:
                raise FileExistsError(
                    f"{root} holds a dataset of a different job; choose another --out"
                )
            return manifest
        manifest = {
            "dataset_id": uuid.uuid4().hex,
            "schema_version": SCHEMA_VERSION,
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "job": job,
            "gripper": gripper,
            "evaluator": evaluator,
            "shards": {},
        }
        atomic_write_json(root / MANIFEST, manifest, sort_keys=True)
        return manifest


def new_temp_shard(root: str | os.PathLike, shard_id: str) -> Path:
    """A fresh private directory for one attempt at writing a shard."""
    path = Path(root) / SHARDS / f"{TEMP_PREFIX}{shard_id}-{uuid.uuid4().hex[:12]}"
    path.mkdir(parents=True)
    return path


def write_shard_files(
    shard_dir: Path,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    object_index: np.ndarray,
    grasps: pa.Table,
    objects: pa.Table,
) -> None:
    """Write images.zarr, grasps.parquet and objects.parquet into ``shard_dir``.

    Parameters
    ----------
    depth : (n, h, w) float32, metres along the camera z axis, 0 where nothing was hit
    intrinsics : (n, 3, 3) float64, pixels
    extrinsics : (n, 4, 4) float64, world-to-camera, OpenCV convention
    object_index : (n,) int32, row of objects.parquet each image shows
    grasps, objects : tables in GRASPS_SCHEMA and OBJECTS_SCHEMA, as ``grasp_table`` and
        ``object_table`` build them
    """
    for table, schema in ((grasps, GRASPS_SCHEMA), (objects, OBJECTS_SCHEMA)):
        if not table.schema.equals(schema, check_metadata=True):
            raise ValueError(
                f"a shard's {schema.metadata[b'table'].decode()} table must be in "
                "its schema: build it with gmd.schema.tables"
            )
    import zarr
    from zarr.codecs import BloscCodec

    n = len(depth)
    height, width = depth.shape[1:] if n else (0, 0)
    group = zarr.open_group(shard_dir / "images.zarr", mode="w", zarr_format=3)
    group.attrs.update({"schema_version": SCHEMA_VERSION, "depth_unit": "m"})
    compressor = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
    arrays = {
        "depth": (np.asarray(depth, np.float32).reshape(n, height, width), (1, height, width)),
        "intrinsics": (np.asarray(intrinsics, np.float64).reshape(n, 3, 3), (max(n, 1), 3, 3)),
        "extrinsics": (np.asarray(extrinsics, np.float64).reshape(n, 4, 4), (max(n, 1), 4, 4)),
        "object_index": (np.asarray(object_index, np.int32).reshape(n), (max(n, 1),)),
        "image_id": (np.arange(n, dtype=np.int32), (max(n, 1),)),
    }
    for name, (values, chunks) in arrays.items():
        chunks = tuple(max(c, 1) for c in chunks)
        array = group.create_array(
            name, shape=values.shape, chunks=chunks, dtype=values.dtype, compressors=compressor
        )
        if n:
            array[...] = values
    pq.write_table(grasps, shard_dir / "grasps.parquet")
    pq.write_table(objects, shard_dir / "objects.parquet")


def commit_shard(
    root: str | os.PathLike, shard_id: str, temp_dir: Path, counts: dict[str, int]
) -> bool:
    """Make a written shard visible. Returns False if it was already committed.

    Idempotent: a second commit of the same shard id (a task that ran twice) discards its
    copy. A directory under the final name that the manifest does not list is the remnant
    of a commit that crashed between rename and manifest write; it is replaced.
    """
    root = Path(root)
    final = root / SHARDS / shard_id
    with _manifest_lock(root):
        manifest = read_manifest(root)
        if shard_id in manifest["shards"]:
            shutil.rmtree(temp_dir, ignore_errors=True)
            return False
        if final.exists():
            shutil.rmtree(final)
        checksums = shard_checksums(temp_dir)
        os.rename(temp_dir, final)
        manifest["shards"][shard_id] = {
            **counts,
            "sha256": checksums,
            "committed": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        }
        atomic_write_json(root / MANIFEST, manifest, sort_keys=True)
    return True


def verify_shard(root: str | os.PathLike, shard_id: str) -> list[str]:
    """What is wrong with a committed shard's files against its manifest checksums; empty
    when it is whole. A truncated, altered, missing or extra file is reported."""
    root = Path(root)
    entry = read_manifest(root)["shards"].get(shard_id)
    if entry is None:
        return [f"shard {shard_id} is not committed"]
    shard_dir = root / SHARDS / shard_id
    problems = []
    for name, expected in entry["sha256"].items():
        path = shard_dir / name
        if not path.exists():
            problems.append(f"{name} is missing")
            continue
        if _checksum(path) != expected:
            problems.append(f"{name} does not match its sha256 in the manifest")
    extra = sorted(p.name for p in shard_dir.iterdir() if p.name not in entry["sha256"])
    problems += [f"{name} is not part of the shard" for name in extra]
    return problems


def withdraw_shard(root: str | os.PathLike, shard_id: str) -> dict[str, Any] | None:
    """Take a committed shard out of the dataset so it can be written again: its manifest
    entry goes first (readers stop seeing it), then its directory. Returns the removed
    entry, or None when the shard was not committed."""
    root = Path(root)
    with _manifest_lock(root):
        manifest = read_manifest(root)
        entry = manifest["shards"].pop(shard_id, None)
        if entry is None:
            return None
        atomic_write_json(root / MANIFEST, manifest, sort_keys=True)
        final = root / SHARDS / shard_id
        if final.exists():
            # A temporary name first, so a crash here leaves what remove_stale_temps clears.
            doomed = final.with_name(f"{TEMP_PREFIX}withdrawn-{shard_id}-{uuid.uuid4().hex[:8]}")
            os.rename(final, doomed)
            shutil.rmtree(doomed, ignore_errors=True)
    return entry


def remove_stale_temps(root: str | os.PathLike) -> int:
    """Delete temporary shard directories left by crashed attempts; returns how many."""
    shards = Path(root) / SHARDS
    stale = [p for p in shards.glob(f"{TEMP_PREFIX}*") if p.is_dir()] if shards.exists() else []
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return len(stale)
