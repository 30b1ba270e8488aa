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

import fsspec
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
    object_id : str, the object the image shows (in a scene, its first object)
    depth : (h, w) float32, metres along the camera z axis, 0 where nothing was hit
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention
    grasps : pyarrow.Table in GRASPS_SCHEMA, the rows of this image (in a scene, every
        object's)
    scene_id : str, the scene the image is a view of; None for a single object
    scene_objects : the scene's object ids: ``instance`` value j + 1 is scene_objects[j]
    instance : (h, w) uint8, which object each pixel shows (0: the table); None for a
        single object
    """

    shard_id: str
    image_id: int
    object_id: str
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    grasps: pa.Table
    scene_id: str | None = None
    scene_objects: tuple[str, ...] = ()
    instance: np.ndarray | None = None


class Dataset:
    """A committed GMD dataset.

    Parameters
    ----------
    url : str, local path or fsspec URL of the dataset directory
    storage_options : dict, passed to fsspec for remote URLs
    """

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None):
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

    def shard_images(self, shard_id: str) -> ShardImages:
        """A committed shard's images with their grasps (its tables read once)."""
        return ShardImages(self, shard_id)

    def iter_images(self) -> Iterator[ImageRecord]:
        """Every image of every committed shard, with its grasps, in shard order."""
        for shard_id in self.shard_ids:
            images = self.shard_images(shard_id)
            for image_id in range(len(images)):
                yield images.record(image_id)


class ShardImages:
    """The images of one committed shard, each with its rows of grasps.parquet.

    The one place an image and its grasps are put together: the reader, the training loader,
    the previews and the API's pages all build their records here. The shard's tables and
    small arrays are read once; depth images are read one at a time, when asked for.

    Parameters
    ----------
    dataset : Dataset
    shard_id : str, a committed shard
    """

    def __init__(self, dataset: Dataset, shard_id: str):
        self.shard_id = shard_id
        self.group = dataset.images_group(shard_id)
        self.grasps = dataset.grasps(shard_id)
        objects = dataset.objects(shard_id)
        self.object_ids = objects.column("object_id").to_pylist()
        self.scene_ids = objects.column("scene_id").to_pylist()
        # A scene's rows are consecutive: its first row -> its object ids, in instance order.
        self._scenes: dict[int, list[str]] = {}
        first = 0
        for row, scene in enumerate(self.scene_ids):
            if row == 0 or scene != self.scene_ids[row - 1]:
                first = row
            if scene is not None:
                self._scenes.setdefault(first, []).append(self.object_ids[row])
        self.object_index = self.group["object_index"][...]
        self.instance = self.group["instance"] if "instance" in self.group else None
        self.intrinsics = self.group["intrinsics"][...]
        self.extrinsics = self.group["extrinsics"][...]
        # Rows of each image, in file order: a stable sort by image id, then one slice each.
        image_ids = self.grasps.column("image_id").to_numpy()
        self._order = np.argsort(image_ids, kind="stable")
        self._starts = np.searchsorted(image_ids[self._order], np.arange(len(self) + 1))

    def __len__(self) -> int:
        return int(self.group["depth"].shape[0])

    def object_id(self, image_id: int) -> str:
        return self.object_ids[int(self.object_index[image_id])]

    def scene_objects(self, image_id: int) -> tuple[str, ...]:
        """The object ids of the image's scene in instance order (none for an object)."""
        return tuple(self._scenes.get(int(self.object_index[image_id]), ()))

    def rows(self, image_id: int) -> pa.Table:
        """The image's rows of grasps.parquet (none for an image without grasps)."""
        start, stop = self._starts[image_id], self._starts[image_id + 1]
        return self.grasps.take(self._order[start:stop])

    def record(self, image_id: int) -> ImageRecord:
        """The image ``image_id`` (0 to len - 1) with its grasps."""
        if not 0 <= image_id < len(self):
            raise IndexError(f"shard {self.shard_id} has no image {image_id}")
        return ImageRecord(
            shard_id=self.shard_id,
            image_id=image_id,
            object_id=self.object_id(image_id),
            depth=self.group["depth"][image_id],
            intrinsics=self.intrinsics[image_id],
            extrinsics=self.extrinsics[image_id],
            grasps=self.rows(image_id),
            scene_id=self.scene_ids[int(self.object_index[image_id])],
            scene_objects=self.scene_objects(image_id),
            instance=None if self.instance is None else self.instance[image_id],
        )


def open_dataset(url: str, storage_options: dict[str, Any] | None = None) -> Dataset:
    """Open a committed GMD dataset at a local path or fsspec URL."""
    return Dataset(url, storage_options)
