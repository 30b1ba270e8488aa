"""Training-side access: a map-style dataset of images and grasps, GR-ConvNet targets, and
splits by object.

Nothing here imports torch: a PyTorch DataLoader takes any object with ``__len__`` and
``__getitem__``, and ``collate`` returns tensors only when torch is installed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from gmd.schema.grasps import PlanarGrasps
from gmd.schema.reader import Dataset, ShardImages, open_dataset


def split_by_object(
    object_ids: Sequence[str], fractions: Mapping[str, float], seed: int = 0
) -> dict[str, list[str]]:
    """Assign whole objects to named splits, so no object is in two splits.

    Parameters
    ----------
    object_ids : object ids (repeats are ignored)
    fractions : split name to share of the objects, e.g. ``{"train": 0.8, "test": 0.2}``;
        the shares must sum to 1
    seed : the permutation's seed; the same ids and seed give the same splits

    Returns
    -------
    splits : split name to its sorted object ids. Counts are the shares times the number of
        objects, rounded by largest remainder, so they sum to the number of objects.
    """
    if not fractions or any(f < 0 for f in fractions.values()):
        raise ValueError(f"fractions must be non-negative shares, got {dict(fractions)}")
    if not math.isclose(sum(fractions.values()), 1.0, abs_tol=1e-6):
        raise ValueError(f"fractions must sum to 1, got {sum(fractions.values())}")
    unique = sorted(set(object_ids))
    exact = np.array([f * len(unique) for f in fractions.values()])
    counts = np.floor(exact).astype(int)
    # Largest remainders get the objects that flooring left over.
    for i in np.argsort(-(exact - counts), kind="stable")[: len(unique) - counts.sum()]:
        counts[i] += 1
    order = np.random.default_rng(seed).permutation(len(unique))
    bounds = np.concatenate([[0], np.cumsum(counts)])
    return {
        name: sorted(unique[i] for i in order[bounds[k] : bounds[k + 1]])
        for k, name in enumerate(fractions)
    }


def grasp_targets(
    grasps: PlanarGrasps, shape: tuple[int, int], shrink: float = 1 / 3
) -> dict[str, np.ndarray]:
    """GG-CNN / GR-ConvNet training maps from the positive grasps of one image.

    Each positive grasp paints its rectangle, shortened along the opening to ``shrink`` of
    its width as GG-CNN does (the centre of a grasp is where it is good), with its quality,
    angle and width. Where rectangles overlap the higher quality wins. With
    ``quality_column="quality"`` (``GraspImageDataset``) the paint is the calibrated quality
    instead of 1, a graded target.

    Parameters
    ----------
    grasps : the image's grasps; only positives (label 1, or all when unlabelled) paint.
        The quality is ``grasps.quality`` where set, else 1.
    shape : (h, w) of the image
    shrink : fraction of the opening width painted, centred on the grasp

    Returns
    -------
    maps : dict of (h, w) float32: ``quality`` in [0, 1]; ``cos`` and ``sin`` of twice the
        image angle (radians from +u towards +v; twice, so the two directions of an axis
        agree); ``width``, the opening in pixels (0 where no grasp painted); ``negative``, 1
        where a negative's rectangle lies and no positive's: the pixels an explicit negative
        vouches for, as a loss mask or weight (a map of positives alone, learnt with an
        unmasked loss, cannot tell "known bad" from "never labelled")
    """
    quality_map = np.zeros(shape, np.float32)
    angle_map = np.zeros(shape, np.float32)
    width_map = np.zeros(shape, np.float32)
    negative_map = np.zeros(shape, np.float32)
    if grasps.labels is not None:
        for inside in _rectangles(grasps[grasps.labels == 0], shape, shrink):
            negative_map[inside] = 1.0
        grasps = grasps.positives
    quality = np.ones(len(grasps)) if grasps.quality is None else grasps.quality
    order = np.argsort(quality, kind="stable")
    for i, inside in zip(order, _rectangles(grasps[order], shape, shrink), strict=True):
        quality_map[inside] = quality[i]
        angle_map[inside] = grasps.angle[i]
        width_map[inside] = grasps.width[i]
    painted = quality_map > 0
    negative_map[painted] = 0.0
    return {
        "quality": quality_map,
        "cos": np.where(painted, np.cos(2 * angle_map), 0).astype(np.float32),
        "sin": np.where(painted, np.sin(2 * angle_map), 0).astype(np.float32),
        "width": width_map,
        "negative": negative_map,
    }


def _rectangles(grasps: PlanarGrasps, shape: tuple[int, int], shrink: float):
    """Per grasp, the (rows, cols) boolean mask of its painted rectangle, as index arrays:
    shortened along the opening to ``shrink`` of its width, its jaw size across."""
    h, w = shape
    # One rectangle per grasp: a few hundred per image, each touching a small box of
    # pixels, so a loop over grasps with vectorised pixels is the cheap way round.
    for i in range(len(grasps)):
        (u, v), angle, width, jaw = (
            grasps.center[i],
            grasps.angle[i],
            grasps.width[i],
            grasps.jaw[i],
        )
        half_along, half_across = width * shrink / 2, jaw / 2
        reach = math.hypot(half_along, half_across)
        r0, r1 = max(int(v - reach), 0), min(int(v + reach) + 2, h)
        c0, c1 = max(int(u - reach), 0), min(int(u + reach) + 2, w)
        if r0 >= r1 or c0 >= c1:
            yield (np.zeros(0, np.int64), np.zeros(0, np.int64))
            continue
        rows, cols = np.mgrid[r0:r1, c0:c1]
        du, dv = cols - u, rows - v
        along = du * math.cos(angle) + dv * math.sin(angle)
        across = -du * math.sin(angle) + dv * math.cos(angle)
        inside = (np.abs(along) <= half_along) & (np.abs(across) <= half_across)
        yield rows[inside], cols[inside]


class GraspImageDataset:
    """Map-style dataset of a GMD dataset's images: item ``i`` is one depth image and its
    grasps. A PyTorch DataLoader takes it as is (use ``collate`` for batches).

    Parameters
    ----------
    dataset : a ``Dataset`` or a local path / fsspec URL
    objects : only images of these object ids (a split from ``split_by_object``), or all
    transform : called on each item dict, returns the item (e.g. adds ``grasp_targets``)
    quality_column : a grasps.parquet column carried as ``PlanarGrasps.quality``
    labeller : relabels each image: called with the image's rows of grasps.parquet (a
        pyarrow.Table), returns (n,) 0/1 labels that replace the ``label`` column's (a
        labelling policy of your own, from the metric columns)

    Items are dicts: ``depth`` (h, w) float32 metres, ``grasps`` PlanarGrasps (labels
    included), ``object_id``, ``shard_id``, ``image_id``, ``intrinsics`` (3, 3) and
    ``extrinsics`` (4, 4) float64.
    """

    def __init__(
        self,
        dataset: Dataset | str,
        objects: Sequence[str] | None = None,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        quality_column: str | None = None,
        labeller: Callable[[Any], np.ndarray] | None = None,
    ):
        self.dataset = dataset if isinstance(dataset, Dataset) else open_dataset(str(dataset))
        self.transform = transform
        self.quality_column = quality_column
        self.labeller = labeller
        wanted = None if objects is None else set(objects)
        self._index: list[tuple[str, int]] = []
        self._object_of: dict[tuple[str, int], str] = {}
        for shard_id in self.dataset.shard_ids:
            group = self.dataset.images_group(shard_id)
            objects = self.dataset.objects(shard_id)
            names = objects.column("object_id").to_pylist()
            scenes = objects.column("scene_id").to_pylist()
            for image_id, row in enumerate(group["object_index"][...]):
                # A scene's views go together, by the scene: its objects lie in other scenes
                # too, so a split by object would share views between the parts.
                object_id = scenes[row] or names[row]
                if wanted is None or object_id in wanted:
                    self._index.append((shard_id, image_id))
                    self._object_of[(shard_id, image_id)] = object_id
        # Opened on first use in each process, so a DataLoader's workers each open their own.
        self._shards: dict[str, ShardImages] = {}

    def __len__(self) -> int:
        return len(self._index)

    @property
    def object_ids(self) -> list[str]:
        """The distinct objects of this dataset's images (of a dataset of scenes: its
        scenes), sorted."""
        return sorted(set(self._object_of.values()))

    def split(self, fractions: Mapping[str, float], seed: int = 0) -> dict[str, GraspImageDataset]:
        """Datasets of disjoint object sets (``split_by_object``), sharing this transform."""
        return {
            name: GraspImageDataset(
                self.dataset, ids, self.transform, self.quality_column, self.labeller
            )
            for name, ids in split_by_object(self.object_ids, fractions, seed).items()
        }

    def _shard(self, shard_id: str) -> ShardImages:
        if shard_id not in self._shards:
            self._shards[shard_id] = self.dataset.shard_images(shard_id)
        return self._shards[shard_id]

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} images")
        shard_id, image_id = self._index[index]
        record = self._shard(shard_id).record(image_id)
        grasps = PlanarGrasps.from_table(record.grasps, record.extrinsics, self.quality_column)
        if self.labeller is not None:
            grasps = dataclasses.replace(grasps, labels=self.labeller(record.grasps))
        item = {
            "depth": record.depth,
            "grasps": grasps,
            "object_id": record.object_id,
            "shard_id": shard_id,
            "image_id": image_id,
            "intrinsics": record.intrinsics,
            "extrinsics": record.extrinsics,
        }
        return self.transform(item) if self.transform else item


def with_targets(item: dict[str, Any], shrink: float = 1 / 3) -> dict[str, Any]:
    """A ``transform`` adding ``grasp_targets`` maps of the item's grasps as ``targets``."""
    item["targets"] = grasp_targets(item["grasps"], item["depth"].shape, shrink)
    return item


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch items whose grasps differ in number: arrays are stacked (as torch tensors when
    torch is installed), grasps and ids stay lists."""
    try:
        import torch

        def stack(values):
            return torch.from_numpy(np.stack(values))
    except ImportError:

        def stack(values):
            return np.stack(values)

    out: dict[str, Any] = {}
    for key, value in batch[0].items():
        values = [item[key] for item in batch]
        if isinstance(value, np.ndarray):
            out[key] = stack(values)
        elif isinstance(value, dict):
            out[key] = {k: stack([v[k] for v in values]) for k in value}
        else:
            out[key] = values
    return out
