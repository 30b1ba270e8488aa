"""A shard assembled object by object, and what a shard task reports of it.

``ShardBuilder`` feeds the writer as each object's results arrive (its images go to the
zarr store at once, so a shard never holds more than one object's), keeps the rows of the
two tables for the end, and counts. ``ShardSummary`` is the typed value a shard task
returns to its driver: where the uncommitted shard lies, its counts and its objects.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gmd.schema.tables import GRASPS_SCHEMA, ObjectRecord, grasp_table, object_table
from gmd.schema.writer import ShardWriter, new_temp_shard


@dataclass(frozen=True)
class ShardCounts:
    """What a shard holds; its manifest entry carries the same counts."""

    objects: int = 0
    failed: int = 0
    images: int = 0
    grasps: int = 0  # rows of grasps.parquet: one per image and grasp
    positives: int = 0
    trials: int = 0
    candidates: int = 0

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ShardCounts:
        """The counts of a manifest entry (which also holds checksums and a time)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: int(v) for k, v in values.items() if k in names})


@dataclass(frozen=True)
class ObjectOutcome:
    """One object of a shard as its job's progress records it."""

    object_id: str
    status: str
    error: str | None
    seconds: float | None

    @classmethod
    def of(cls, record: ObjectRecord) -> ObjectOutcome:
        return cls(record.object_id, record.status, record.error, record.seconds)


@dataclass(frozen=True)
class ShardSummary:
    """A shard task's result: the uncommitted shard and what it holds.

    Attributes
    ----------
    temp_dir : Path, the shard's folder, to commit (``gmd.schema.writer.commit_shard``)
    seconds : float, the task's wall time: its objects and the shard's writing
    """

    shard_id: str
    temp_dir: Path
    counts: ShardCounts
    objects: list[ObjectOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def failed(self) -> list[ObjectOutcome]:
        return [o for o in self.objects if o.status == "failed"]


class ShardBuilder:
    """One shard's files, built as its objects are annotated.

    Parameters
    ----------
    shard_id : str
    dataset_root : str, the dataset the shard will be committed to
    height, width : int, pixels of every depth image
    """

    def __init__(self, shard_id: str, dataset_root: str, height: int, width: int):
        self.shard_id = shard_id
        self.writer = ShardWriter(new_temp_shard(dataset_root, shard_id), height, width)
        self.records: list[ObjectRecord] = []
        self._grasps: list[dict[str, np.ndarray]] = []

    def add(
        self,
        record: ObjectRecord,
        depth: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        extrinsics: np.ndarray | None = None,
        grasps: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Add one object: its record, and (unless it failed) its images and grasp rows.

        Parameters
        ----------
        depth : (k, h, w) float32; intrinsics (k, 3, 3); extrinsics (k, 4, 4)
        grasps : grasps.parquet columns except ``object_id``, ``image_id`` counting the
            object's own images from 0
        """
        index = len(self.records)
        self.records.append(record)
        if depth is None:
            return
        first = self.writer.add_images(
            depth, intrinsics, extrinsics, np.full(len(depth), index, np.int32)
        )
        columns = dict(grasps or {})
        columns["image_id"] = columns["image_id"] + first
        columns["object_id"] = np.full(len(columns["image_id"]), record.object_id, object)
        columns["scene_id"] = np.full(len(columns["image_id"]), None, object)
        self._grasps.append(columns)

    def add_scene(
        self,
        records: list[ObjectRecord],
        depth: np.ndarray | None = None,
        instance: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        extrinsics: np.ndarray | None = None,
        grasps: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Add one scene: its objects' records (consecutive rows, in the scene's order, each
        with the scene's id), and unless it failed its views and every object's grasp rows.

        Parameters
        ----------
        depth : (k, h, w) float32; intrinsics (k, 3, 3); extrinsics (k, 4, 4)
        instance : (k, h, w) uint8, 0 for the table, else 1 + the object's index in
            ``records``
        grasps : grasps.parquet columns except ``scene_id``, with ``object_id``, and
            ``image_id`` counting the scene's own views from 0
        """
        scenes = {record.scene_id for record in records}
        if len(scenes) != 1 or None in scenes:
            raise ValueError("a scene's records all carry its scene_id")
        first_row = len(self.records)
        self.records.extend(records)
        if depth is None:
            return
        # Each view points at the scene's first row; instance value j + 1 is row first + j.
        first = self.writer.add_images(
            depth, intrinsics, extrinsics, np.full(len(depth), first_row, np.int32), instance
        )
        if grasps:  # a scene where nothing showed has views and no grasps
            columns = dict(grasps)
            columns["image_id"] = columns["image_id"] + first
            columns["scene_id"] = np.full(len(columns["image_id"]), records[0].scene_id, object)
            self._grasps.append(columns)

    def finish(self, seconds: float = 0.0) -> ShardSummary:
        """Write the tables, make the shard durable, and sum it up (not committed yet)."""
        parts = self._grasps
        grasps = (
            grasp_table({key: np.concatenate([p[key] for p in parts]) for key in parts[0]})
            if parts
            else GRASPS_SCHEMA.empty_table()
        )
        path = self.writer.finish(grasps, object_table(self.records))
        labels = grasps.column("label").to_numpy()
        counts = ShardCounts(
            objects=len(self.records),
            failed=sum(r.status == "failed" for r in self.records),
            images=self.writer.images,
            grasps=len(labels),
            positives=int(labels.sum()),
            trials=sum(r.n_trials or 0 for r in self.records),
            candidates=sum(r.n_candidates or 0 for r in self.records),
        )
        outcomes = [ObjectOutcome.of(r) for r in self.records]
        return ShardSummary(self.shard_id, path, counts, outcomes, seconds)
