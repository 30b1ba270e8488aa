"""The planar grasp type: image-space grasps as packed arrays behind named properties.

One type serves the loader, the target maker, the exporters and the evaluation helpers, so
the centre / angle / width conventions of schema/README.md are applied in one place.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from gmd.schema.conventions import grasp_corners, project_points, wrap_angle

# Column order of ``PlanarGrasps.packed``.
FIELDS = ("u", "v", "angle", "width", "jaw", "depth")


@dataclass(frozen=True, eq=False)
class PlanarGrasps:
    """Parallel-jaw grasps in one image.

    Parameters
    ----------
    packed : (n, 6) float64, columns ``FIELDS``: centre u (column) and v (row) in pixels,
        image angle in radians in [-pi/2, pi/2) from +u towards +v, opening width along the
        axis and jaw size across it in pixels, and the grasp centre's depth along the camera
        z axis in metres (NaN where unknown)
    labels : (n,) int8, 1 = feasible, or None for unlabelled grasps (predictions)
    quality : (n,) float64 in [0, 1] or None; the target maker's quality map takes it
    """

    packed: np.ndarray
    labels: np.ndarray | None = None
    quality: np.ndarray | None = None

    def __post_init__(self):
        packed = np.asarray(self.packed, dtype=np.float64).reshape(-1, len(FIELDS))
        object.__setattr__(self, "packed", packed)
        for name in ("labels", "quality"):
            values = getattr(self, name)
            if values is not None:
                values = np.asarray(values, np.int8 if name == "labels" else np.float64)
                if values.shape != (len(packed),):
                    raise ValueError(f"{name} has shape {values.shape}, expected ({len(packed)},)")
                object.__setattr__(self, name, values)

    @classmethod
    def from_arrays(
        cls,
        u: np.ndarray,
        v: np.ndarray,
        angle: np.ndarray,
        width: np.ndarray,
        jaw: np.ndarray,
        depth: np.ndarray | None = None,
        labels: np.ndarray | None = None,
        quality: np.ndarray | None = None,
    ) -> PlanarGrasps:
        """Grasps from one array per field; the angle is wrapped to [-pi/2, pi/2)."""
        u = np.asarray(u, np.float64).reshape(-1)
        depth = np.full(len(u), np.nan) if depth is None else depth
        packed = np.column_stack([u, v, wrap_angle(angle), width, jaw, depth])
        return cls(packed, labels, quality)

    @classmethod
    def from_table(
        cls,
        grasps: pa.Table,
        extrinsics: np.ndarray | None = None,
        quality_column: str | None = None,
    ) -> PlanarGrasps:
        """The grasps of one image from its rows of grasps.parquet.

        Parameters
        ----------
        grasps : pyarrow.Table with the image columns ``u v angle width_px jaw_px``, world
            ``x y z`` and ``label``
        extrinsics : (4, 4) float64, world-to-camera; gives each grasp centre's depth
        quality_column : a column in [0, 1] (``p_xgb``, say) to carry as quality; nulls
            become 0. By default the label is the quality.
        """
        column = {name: grasps.column(name).to_numpy() for name in ("u", "v", "angle")}
        depth = None
        if extrinsics is not None and len(grasps):
            centres = np.column_stack([grasps.column(k).to_numpy() for k in ("x", "y", "z")])
            _, depth = project_points(centres, np.eye(3), extrinsics)
        labels = grasps.column("label").to_numpy() if "label" in grasps.column_names else None
        quality = None
        if quality_column is not None:
            quality = np.nan_to_num(
                grasps.column(quality_column).to_numpy(zero_copy_only=False).astype(np.float64)
            )
        return cls.from_arrays(
            column["u"],
            column["v"],
            column["angle"],
            grasps.column("width_px").to_numpy(),
            grasps.column("jaw_px").to_numpy(),
            depth,
            labels,
            quality,
        )

    @classmethod
    def from_rectangles(cls, corners: np.ndarray, labels: np.ndarray | None = None):
        """Grasps from (n, 4, 2) rectangle corners in the order ``to_rectangles`` gives:
        corner 0 to 1 runs along the grasp axis (the opening), 1 to 2 across it (the jaw)."""
        corners = np.asarray(corners, np.float64).reshape(-1, 4, 2)
        center = corners.mean(axis=1)
        along = corners[:, 1] - corners[:, 0]
        across = corners[:, 2] - corners[:, 1]
        return cls.from_arrays(
            center[:, 0],
            center[:, 1],
            np.arctan2(along[:, 1], along[:, 0]),
            np.linalg.norm(along, axis=1),
            np.linalg.norm(across, axis=1),
            labels=labels,
        )

    @classmethod
    def concatenate(cls, parts: Sequence[PlanarGrasps]) -> PlanarGrasps:
        parts = list(parts)
        if not parts:
            return cls(np.zeros((0, len(FIELDS))))

        def joined(name):
            values = [getattr(p, name) for p in parts]
            return None if any(v is None for v in values) else np.concatenate(values)

        return cls(np.concatenate([p.packed for p in parts]), joined("labels"), joined("quality"))

    def __len__(self) -> int:
        return len(self.packed)

    def __getitem__(self, index) -> PlanarGrasps:
        """A subset: an integer array, a boolean mask or a slice."""
        if isinstance(index, int | np.integer):
            index = [index]

        def part(values):
            return None if values is None else values[index]

        return PlanarGrasps(self.packed[index], part(self.labels), part(self.quality))

    def __repr__(self) -> str:
        labelled = "" if self.labels is None else f", {int(self.labels.sum())} positive"
        return f"PlanarGrasps({len(self)} grasps{labelled})"

    @property
    def center(self) -> np.ndarray:
        """(n, 2) float64, pixels (u, v)."""
        return self.packed[:, 0:2]

    @property
    def angle(self) -> np.ndarray:
        """(n,) float64, radians in [-pi/2, pi/2), from +u towards +v."""
        return self.packed[:, 2]

    @property
    def width(self) -> np.ndarray:
        """(n,) float64, pixels, opening along the grasp axis."""
        return self.packed[:, 3]

    @property
    def jaw(self) -> np.ndarray:
        """(n,) float64, pixels, jaw size across the grasp axis."""
        return self.packed[:, 4]

    @property
    def depth(self) -> np.ndarray:
        """(n,) float64, metres along the camera z axis; NaN where unknown."""
        return self.packed[:, 5]

    @property
    def positives(self) -> PlanarGrasps:
        if self.labels is None:
            raise ValueError("these grasps carry no labels")
        return self[self.labels == 1]

    def to_rectangles(self) -> np.ndarray:
        """(n, 4, 2) float64 corners (u, v) in pixels: 0 to 1 along the axis, 1 to 2 across."""
        return grasp_corners(self.center[:, 0], self.center[:, 1], self.angle, self.width, self.jaw)

    def transformed(self, scale: float, offset: tuple[float, float] = (0.0, 0.0)):
        """The same grasps in an image resampled by ``scale`` and shifted by ``offset`` pixels.

        Pixel (0, 0) is the centre of the top-left pixel, so a point at pixel coordinate p
        lies at p + 0.5 from the image edge and maps to (p + 0.5) * scale - 0.5 + offset.
        """
        packed = self.packed.copy()
        packed[:, 0:2] = (packed[:, 0:2] + 0.5) * scale - 0.5 + np.asarray(offset, np.float64)
        packed[:, 3:5] *= scale
        return PlanarGrasps(packed, self.labels, self.quality)

    def to_jacquard_lines(self) -> list[str]:
        """One ``x;y;theta;w;h`` line per grasp, as the Jacquard dataset writes them.

        x, y: centre in pixels (column, row). theta: degrees from +x towards +y, the image's
        row axis, which is clockwise on screen (GG-CNN and GR-ConvNet's Jacquard reader negate
        it into their counter-clockwise angle). w: opening width, h: jaw size, pixels.
        """
        degrees = np.rad2deg(self.angle)
        return [
            f"{u:.2f};{v:.2f};{theta:.2f};{w:.2f};{h:.2f}"
            for (u, v), theta, w, h in zip(self.center, degrees, self.width, self.jaw, strict=True)
        ]

    def to_cornell_lines(self) -> list[str]:
        """Four ``x y`` lines per grasp, the rectangle's corners as the Cornell dataset writes
        them (column then row, pixels); corners 0 to 1 run along the opening, as GG-CNN and
        GR-ConvNet's Cornell readers take them."""
        return [f"{u:.2f} {v:.2f}" for rectangle in self.to_rectangles() for u, v in rectangle]
