"""Which objects each scene of a job holds: drawn from the job's seed and the scene's index.

Light on purpose (no mesh, physics or rendering library): the API and the job queue count a
scene job's objects with it before anything runs, and the coordinator plans its shards.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from gmd.workers.corpus import CorpusEntry


def object_rng(seed: int, object_id: str) -> np.random.Generator:
    """A generator that depends only on the job seed and the object, not on sharding."""
    digest = hashlib.sha256(object_id.encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


def scene_id(index: int) -> str:
    return f"scene-{index:06d}"


def draw_scene_entries(
    entries: list[CorpusEntry], index: int, seed: int, objects: tuple[int, int]
) -> list[CorpusEntry]:
    """The corpus objects of scene ``index``: between ``objects[0]`` and ``objects[1]`` of
    them (fewer when the corpus is smaller), drawn without replacement from the job's seed
    and the index alone, so a scene does not depend on which worker builds it."""
    low, high = objects
    if not 1 <= low <= high:
        raise ValueError(f"a scene holds MIN to MAX objects, 1 <= MIN <= MAX; got {low}:{high}")
    rng = object_rng(seed, f"{scene_id(index)}\0objects")
    count = min(int(rng.integers(low, high + 1)), len(entries))
    return [entries[i] for i in sorted(rng.choice(len(entries), count, replace=False))]


@dataclass(frozen=True)
class SceneDraw:
    """A scene to make: its index and the corpus objects drawn for it."""

    index: int
    entries: tuple[CorpusEntry, ...]

    @property
    def object_id(self) -> str:
        # What a shard plan names its members by (``gmd.services.coordinator``).
        return scene_id(self.index)

    @property
    def member_ids(self) -> list[str]:
        """Its objects as a job's records name them: scene and object."""
        return [f"{self.object_id}/{entry.object_id}" for entry in self.entries]


def scene_count(corpus_size: int, spec) -> int:
    """``spec.scenes``, or as many scenes as hold each corpus object once on average."""
    low, high = spec.scene_range
    return spec.scenes or max(1, math.ceil(corpus_size / ((low + high) / 2)))


def scene_draws(entries: list[CorpusEntry], spec) -> list[SceneDraw]:
    """The scenes of a job whose spec (``JobSpec``) has ``scene_objects``."""
    objects = spec.scene_range
    return [
        SceneDraw(i, tuple(draw_scene_entries(entries, i, spec.seed, objects)))
        for i in range(scene_count(len(entries), spec))
    ]


def job_items(entries: list[CorpusEntry], spec) -> list:
    """What a job's shards hold: its corpus objects, or its scenes."""
    return scene_draws(entries, spec) if spec.scene_range else list(entries)


def annotations(items: list) -> int:
    """Objects a job annotates: one per corpus object, or one per object of each scene."""
    return sum(len(item.entries) if isinstance(item, SceneDraw) else 1 for item in items)


def member_ids(items: list) -> list[str]:
    """The ids a job's records give the objects of ``items``."""
    return [
        m
        for item in items
        for m in (item.member_ids if isinstance(item, SceneDraw) else [item.object_id])
    ]
