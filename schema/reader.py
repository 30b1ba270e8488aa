"""Open a GMD dataset, local or at any fsspec URL, and iterate images with their grasps.

Only shards listed in the manifest are read: a shard being written or left by a crash is
invisible.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gmd.schema.tables import GRASPS_SCHEMA, OBJECTS_SCHEMA, SCHEMA_VERSION


@dataclass(frozen=True)
class ImageRecord:
    """One depth image and the grasps annotated in it.

    Attributes
    ----------
    shard_id : str
    image_id : int, index of the image within its shard
    object_id : str
    depth : (h, w) float32, metres along the camera z axis, 0 where nothing was hit
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention
    grasps : pyarrow.Table in GRASPS_SCHEMA, the rows of this image
    """

    shard_id: str
    image_id: int
    object_id: str
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    grasps: pa.Table


class Dataset:
    """A committed GMD dataset.

    Parameters
    ----------
    url : str, local path or fsspec URL of the dataset directory
    storage_options : dict, passed to fsspec for remote URLs
    """

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None):
        import fsspec

        self.url = str(url).rstrip("/")
        self.storage_options = storage_options or {}
        self.fs, self.root = fsspec.core.url_to_fs(self.url, **self.storage_options)
        try:
            with self.fs.open(f"{self.root}/manifest.json", "r") as handle:
                self.manifest: dict[str, Any] = json.load(handle)
        except FileNotFoundError:
            raise FileNotFoundError(f"no GMD dataset at {url}: manifest.json is missing") from None
        major = str(self.manifest.get("schema_version", "")).split(".")[0]
        if major != SCHEMA_VERSION.split(".")[0]:
            raise ValueError(
                f"{url} has schema version {self.manifest.get('schema_version')}, "
                f"this reader reads {SCHEMA_VERSION}"
            )

    @property
    def shard_ids(self) -> list[str]:
        return sorted(self.manifest["shards"])

    def _path(self, shard_id: str, name: str) -> str:
        if shard_id not in self.manifest["shards"]:
            raise KeyError(f"shard {shard_id} is not committed in this dataset")
        return f"{self.root}/shards/{shard_id}/{name}"

    def grasps(self, shard_id: str | None = None) -> pa.Table:
        """All grasp rows, of one shard or of the whole dataset, with a ``shard_id`` column."""
        return self._table("grasps.parquet", GRASPS_SCHEMA, shard_id)

    def objects(self, shard_id: str | None = None) -> pa.Table:
        """All object rows, of one shard or of the whole dataset, with a ``shard_id`` column."""
        return self._table("objects.parquet", OBJECTS_SCHEMA, shard_id)

    def _table(self, name: str, schema: pa.Schema, shard_id: str | None) -> pa.Table:
        shard_ids = [shard_id] if shard_id else self.shard_ids
        tables = []
        for sid in shard_ids:
            table = pq.read_table(self._path(sid, name), filesystem=self.fs, schema=schema)
            tables.append(
                table.append_column("shard_id", pa.array([sid] * len(table), pa.string()))
            )
        if not tables:
            return schema.empty_table().append_column("shard_id", pa.array([], pa.string()))
        return pa.concat_tables(tables)

    def images_group(self, shard_id: str):
        """The shard's images.zarr group, opened read-only."""
        import zarr
        from zarr.storage import FsspecStore, LocalStore

        path = self._path(shard_id, "images.zarr")
        protocols = self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,)
        if "file" in protocols or "local" in protocols:
            store = LocalStore(path, read_only=True)
        else:
            store = FsspecStore(self.fs, path=path, read_only=True)
        return zarr.open_group(store=store, mode="r")

    @cached_property
    def counts(self) -> dict[str, int]:
        """Totals over committed shards, as recorded in the manifest."""
        totals: dict[str, int] = {}
        for entry in self.manifest["shards"].values():
            for key, value in entry.items():
                if isinstance(value, int):
                    totals[key] = totals.get(key, 0) + value
        return totals

    def __len__(self) -> int:
        return self.counts.get("images", 0)

    def iter_images(self) -> Iterator[ImageRecord]:
        """Every image of every committed shard, with its grasps, in shard order."""
        for shard_id in self.shard_ids:
            group = self.images_group(shard_id)
            objects = self.objects(shard_id).column("object_id").to_pylist()
            grasps = self.grasps(shard_id)
            image_ids = grasps.column("image_id").to_numpy()
            object_index = group["object_index"][...]
            intrinsics = group["intrinsics"][...]
            extrinsics = group["extrinsics"][...]
            for image_id in range(group["depth"].shape[0]):
                yield ImageRecord(
                    shard_id=shard_id,
                    image_id=image_id,
                    object_id=objects[object_index[image_id]],
                    depth=group["depth"][image_id],
                    intrinsics=intrinsics[image_id],
                    extrinsics=extrinsics[image_id],
                    grasps=grasps.filter(pa.array(image_ids == image_id)),
                )


def open_dataset(url: str, storage_options: dict[str, Any] | None = None) -> Dataset:
    """Open a committed GMD dataset at a local path or fsspec URL."""
    return Dataset(url, storage_options)
