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

from gmd.schema.files import (
    STAGING_PREFIX,
    atomic_write_json,
    file_checksums,
    fsync_tree,
    remove_aside,
    rename_into_place,
    sha256_file,
    sha256_tree,
    tree_digest,
)
from gmd.schema.tables import GRASPS_SCHEMA, OBJECTS_SCHEMA, SCHEMA_VERSION

MANIFEST = "manifest.json"
SHARDS = "shards"
# One prefix for this module's temporary shards and what rename_into_place and remove_aside
# set aside, so remove_stale_temps clears the leftovers of both.
TEMP_PREFIX = STAGING_PREFIX


SHARD_FILES = ("images.zarr", "grasps.parquet", "objects.parquet")


def _checksum(path: Path) -> str:
    return sha256_tree(path) if path.is_dir() else sha256_file(path)


def shard_checksums(
    shard_dir: Path, files: dict[str, dict[str, Any]] | None = None
) -> dict[str, str]:
    """sha256 of each file of a shard, the zarr store hashed as one tree; from ``files``
    (``file_checksums`` of the shard) when given, else read afresh."""
    if files is None:
        return {name: _checksum(shard_dir / name) for name in SHARD_FILES}
    checksums = {}
    for name in SHARD_FILES:
        if name in files:
            checksums[name] = files[name]["sha256"]
        else:
            prefix = f"{name}/"
            checksums[name] = tree_digest(
                (relative.removeprefix(prefix), recorded["sha256"])
                for relative, recorded in files.items()
                if relative.startswith(prefix)
            )
    return checksums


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
                    f"{root} holds a dataset of a different job (its "
                    f"{', '.join(_differences(manifest, job, gripper))} differ); "
                    "choose another --out"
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


def _differences(
    manifest: dict[str, Any], job: dict[str, Any], gripper: dict[str, Any]
) -> list[str]:
    """What of a job an existing dataset's manifest records differently: the job record's
    entries (``params.seed``, ``objects``, ``shard_plan``, ...) and the gripper."""
    recorded = manifest.get("job") or {}
    found = []
    for key in sorted(recorded.keys() | job.keys()):
        old, new = recorded.get(key), job.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            found += [
                f"{key}.{k}" for k in sorted(old.keys() | new.keys()) if old.get(k) != new.get(k)
            ]
        elif old != new:
            found.append(key)
    return found + (["gripper"] if manifest.get("gripper") != gripper else [])


def new_temp_shard(root: str | os.PathLike, shard_id: str) -> Path:
    """A fresh private directory for one attempt at writing a shard."""
    path = Path(root) / SHARDS / f"{TEMP_PREFIX}{shard_id}-{uuid.uuid4().hex[:12]}"
    path.mkdir(parents=True)
    return path


# Images per chunk of the small per-image arrays, and each array's shape past the image axis.
SMALL_CHUNK = 256
SMALL_ARRAYS = {
    "intrinsics": ((3, 3), np.float64),
    "extrinsics": ((4, 4), np.float64),
    "object_index": ((), np.int32),
    "image_id": ((), np.int32),
}


class ShardWriter:
    """The files of one shard, written into ``shard_dir`` object by object.

    Depth images are written as each object's come (``add_images``), so a shard never holds
    more than one object's in memory; ``finish`` writes the small per-image arrays and the
    two tables and makes every file durable (fsync) before the shard is committed.

    Parameters
    ----------
    shard_dir : Path, a fresh directory (``new_temp_shard``)
    height, width : int, pixels of every depth image
    """

    def __init__(self, shard_dir: Path, height: int, width: int):
        import zarr
        from zarr.codecs import BloscCodec

        self.path = Path(shard_dir)
        self.images = 0
        self._frame = (height, width)
        # Created with its attributes in one write (what an earlier attempt left is replaced).
        self._group = zarr.create_group(
            self.path / "images.zarr",
            zarr_format=3,
            attributes={"schema_version": SCHEMA_VERSION, "depth_unit": "m"},
            overwrite=True,
        )
        self._compressor = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
        # The depth array is created with the first object's images (its shape known, no
        # resize) and grows with each later object's. The small per-image arrays (a few
        # hundred bytes an image) wait in memory for ``finish``: a zarr append rewrites the
        # array's metadata and its partial chunk, and four such appends took 40 % of an
        # object's writing (5 views of 600 px).
        self._depth = None
        # Scenes' instance masks, written as the depth is; a shard holds scenes only or
        # single objects only, so the array has a row for every image or is absent.
        self._instance = None
        self._small: dict[str, list[np.ndarray]] = {name: [] for name in SMALL_ARRAYS}

    def _create_array(self, name: str, values: np.ndarray, chunk_rows: int) -> Any:
        # Created with its values in one call: zarr's CPU work per array (metadata, dtype,
        # codecs, about 3 ms) is the floor of a small shard's writing.
        return self._group.create_array(
            name,
            data=values,
            chunks=(chunk_rows, *(max(side, 1) for side in values.shape[1:])),
            compressors=self._compressor,
        )

    def add_images(
        self,
        depth: np.ndarray,
        intrinsics: np.ndarray,
        extrinsics: np.ndarray,
        object_index: np.ndarray,
        instance: np.ndarray | None = None,
    ) -> int:
        """Append images; returns the shard's image id of the first.

        Parameters
        ----------
        depth : (k, h, w) float32, metres along the camera z axis, 0 where nothing was hit
        intrinsics : (k, 3, 3) float64, pixels
        extrinsics : (k, 4, 4) float64, world-to-camera, OpenCV convention
        object_index : (k,) int32, row of objects.parquet each image shows (a scene's
            first row)
        instance : (k, h, w) uint8, a scene's instance masks: 0 for the table, j + 1 for
            the object of row ``object_index + j``; None for single objects
        """
        first, k = self.images, len(depth)
        if (instance is None) != (self._instance is None) and first > 0:
            raise ValueError("a shard holds scenes (with instance masks) or single objects")
        depth = np.asarray(depth, np.float32)
        if self._depth is None:
            self._depth = self._create_array("depth", depth, 1)
        else:
            self._depth.resize((first + k, *self._depth.shape[1:]))
            self._depth[first : first + k] = depth
        if instance is not None:
            instance = np.asarray(instance, np.uint8)
            if instance.shape != depth.shape:
                raise ValueError("instance masks have the depth images' shape")
            if self._instance is None:
                self._instance = self._create_array("instance", instance, 1)
            else:
                self._instance.resize((first + k, *self._instance.shape[1:]))
                self._instance[first : first + k] = instance
        small = {
            "intrinsics": np.asarray(intrinsics, np.float64).reshape(k, 3, 3),
            "extrinsics": np.asarray(extrinsics, np.float64).reshape(k, 4, 4),
            "object_index": np.asarray(object_index, np.int32).reshape(k),
            "image_id": np.arange(first, first + k, dtype=np.int32),
        }
        for name, values in small.items():
            self._small[name].append(values)
        self.images += k
        return first

    def finish(self, grasps: pa.Table, objects: pa.Table) -> Path:
        """Write grasps.parquet and objects.parquet, then fsync every file and folder.

        Parameters
        ----------
        grasps, objects : tables in GRASPS_SCHEMA and OBJECTS_SCHEMA, as ``grasp_table`` and
            ``object_table`` build them (nothing is cast here)
        """
        for table, schema in ((grasps, GRASPS_SCHEMA), (objects, OBJECTS_SCHEMA)):
            if not table.schema.equals(schema, check_metadata=True):
                raise ValueError(
                    f"a shard's {schema.metadata[b'table'].decode()} table must be in "
                    "its schema: build it with gmd.schema.tables"
                )
        # One after another: zarr's work here is CPU-bound, and side by side in threads the
        # four small arrays took 15-17 ms of CPU against 12 one after another (an ad-hoc
        # timing); a shard's whole writing showed no difference either way.
        for name, (shape, dtype) in SMALL_ARRAYS.items():
            parts = self._small[name]
            values = np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)
            self._create_array(name, values, SMALL_CHUNK)
        if self._depth is None:  # no image at all: every object of the shard failed
            self._create_array("depth", np.zeros((0, *self._frame), np.float32), 1)
        write_parquet(grasps, self.path / "grasps.parquet")
        write_parquet(objects, self.path / "objects.parquet")
        fsync_tree(self.path)
        return self.path


def write_parquet(table: pa.Table, path: Path) -> None:
    """Write a table; an empty one as a file with its schema and no row group at all.

    pyarrow writes an empty table as one row group of 0 rows, which readers that size their
    batches by the first row group refuse (Hugging Face ``datasets``: "BatchSize must be
    greater than 0"); a shard whose objects kept no grasp is common since the fill-in
    budget (docs/evaluator.md).
    """
    if table.num_rows:
        pq.write_table(table, path)
    else:
        pq.ParquetWriter(path, table.schema).close()


def write_shard_files(
    shard_dir: Path,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    object_index: np.ndarray,
    grasps: pa.Table,
    objects: pa.Table,
) -> None:
    """Write a whole shard's files into ``shard_dir`` at once (see ``ShardWriter``).

    Parameters
    ----------
    depth : (n, h, w) float32; intrinsics (n, 3, 3); extrinsics (n, 4, 4); object_index (n,)
    grasps, objects : tables in GRASPS_SCHEMA and OBJECTS_SCHEMA
    """
    height, width = depth.shape[1:] if len(depth) else (0, 0)
    writer = ShardWriter(shard_dir, height, width)
    if len(depth):
        writer.add_images(depth, intrinsics, extrinsics, object_index)
    writer.finish(grasps, objects)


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
        files = file_checksums(temp_dir)
        # The manifest does not list what is under the final name: a remnant, replaced.
        # sync=False: ShardWriter.finish made the files durable, and a second pass over them
        # here would hold every other committer's lock.
        rename_into_place(temp_dir, final, existing="replace", sync=False)
        manifest["shards"][shard_id] = {
            **counts,
            "sha256": shard_checksums(final, files),
            "files": files,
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
    if not shard_dir.is_dir():
        return [f"shard {shard_id}'s folder is missing"]
    problems = []
    outside = [
        name
        for name in [*entry.get("files", {}), *entry.get("sha256", {})]
        if not (shard_dir / name).resolve().is_relative_to(shard_dir.resolve())
    ]
    if outside:  # a manifest edited or pulled from a hostile server: open none of it
        return [f"the manifest names {name!r}, outside the shard; refused" for name in outside]
    for relative, recorded in entry.get("files", {}).items():
        path = shard_dir / relative
        if not path.is_file():
            problems.append(f"{relative} is missing")
        elif path.stat().st_size != recorded["size"] or sha256_file(path) != recorded["sha256"]:
            problems.append(f"{relative} does not match its sha256 in the manifest")
    if entry.get("files"):
        listed = set(entry["files"])
        problems += [
            f"{p.relative_to(shard_dir).as_posix()} is not part of the shard"
            for p in sorted(shard_dir.rglob("*"))
            if p.is_file() and p.relative_to(shard_dir).as_posix() not in listed
        ]
        return problems
    # Shards committed before per-file checksums: their files, hashed tree by tree.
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
        # A crash mid-way leaves what remove_stale_temps clears, not a part of the shard.
        remove_aside(root / SHARDS / shard_id)
    return entry


def remove_stale_temps(root: str | os.PathLike) -> int:
    """Delete temporary shard directories left by crashed attempts; returns how many."""
    shards = Path(root) / SHARDS
    stale = [p for p in shards.glob(f"{TEMP_PREFIX}*") if p.is_dir()] if shards.exists() else []
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return len(stale)
