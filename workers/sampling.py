"""Dense planar grasp candidates (the paper's §4.1-4.2): a centre grid times an angle set.

Centres lie on a grid over the object's xy bounding box extended by the gripper's maximum
opening (half on each side); a candidate is kept when its closing segment meets the box. The
grasp plane lies ``depth`` below the object's top, at most the fingers' reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gmd.workers.gripper import GripperSpec
from gmd.workers.job import JOB_DEFAULTS


@dataclass(frozen=True)
class SamplingParams:
    # The density is a job option: its default is the spec's (``gmd.workers.job``).
    grid_step: float = JOB_DEFAULTS.grid_step  # m between neighbouring centres
    n_angles: int = JOB_DEFAULTS.angles  # uniformly over [-pi/2, pi/2)
    depth: float = 0.10  # m below the object's top for the grasp plane (the paper's D)
    plane_clearance: float = 0.015  # m, lowest grasp plane above the table
    # m the palm stays above the object's top: the plane is at most the gripper's reach
    # less this below the top, so a top-down hand never puts its palm into the object.
    reach_margin: float = 0.01

    def __post_init__(self) -> None:
        if self.grid_step <= 0:
            raise ValueError(f"grid step must be positive, got {self.grid_step}")
        if self.n_angles < 1:
            raise ValueError(f"need at least one angle, got {self.n_angles}")


@dataclass
class Candidates:
    """Planar grasp candidates of one object.

    Attributes
    ----------
    centers : (n, 3) float64, metres, world frame; z is the grasp plane height
    phis : (n,) float64, radians in [-pi/2, pi/2), axis from world +x towards +y
    """

    centers: np.ndarray
    phis: np.ndarray

    def __len__(self) -> int:
        return len(self.phis)

    @property
    def axes(self) -> np.ndarray:
        """(n, 3) float64, unit closing axes in the world frame."""
        return np.stack([np.cos(self.phis), np.sin(self.phis), np.zeros_like(self.phis)], axis=1)


def angle_set(n_angles: int) -> np.ndarray:
    """(n_angles,) float64, radians: -pi/2 + k pi / n_angles."""
    return -np.pi / 2 + np.arange(n_angles) * (np.pi / n_angles)


def grasp_height(top: float, params: SamplingParams, gripper: GripperSpec) -> float:
    """Grasp plane height: ``depth`` below the top but at most the fingers' reach less the
    margin (``gripper.reach - reach_margin``), and never below the clearance."""
    depth = min(params.depth, gripper.reach - params.reach_margin)
    return max(top - depth, params.plane_clearance)


def segments_meet_box(
    starts: np.ndarray, ends: np.ndarray, box_min: np.ndarray, box_max: np.ndarray
) -> np.ndarray:
    """Whether 2-D segments meet an axis-aligned box (slab clipping, vectorised).

    Parameters
    ----------
    starts, ends : (n, 2) float64, segment end points
    box_min, box_max : (2,) float64, box corners

    Returns
    -------
    meets : (n,) bool
    """
    direction = ends - starts
    t_low = np.zeros(len(starts))
    t_high = np.ones(len(starts))
    inside = np.ones(len(starts), dtype=bool)
    for axis in range(2):
        d = direction[:, axis]
        s = starts[:, axis]
        parallel = np.abs(d) < 1e-12
        inside &= ~parallel | ((s >= box_min[axis]) & (s <= box_max[axis]))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (box_min[axis] - s) / d
            t2 = (box_max[axis] - s) / d
        near = np.where(parallel, -np.inf, np.minimum(t1, t2))
        far = np.where(parallel, np.inf, np.maximum(t1, t2))
        t_low = np.maximum(t_low, near)
        t_high = np.minimum(t_high, far)
    return inside & (t_low <= t_high)


def sample_candidates(
    bounds: np.ndarray, gripper: GripperSpec, params: SamplingParams = SamplingParams()
) -> Candidates:
    """All candidates of an object with world bounds ``bounds``.

    Parameters
    ----------
    bounds : (2, 3) float64, metres, the object's axis-aligned bounds (min, max)
    gripper : GripperSpec, its maximum opening spans the grid, its reach sets the plane

    Returns
    -------
    candidates : Candidates, grid-major then angle order
    """
    bounds = np.asarray(bounds, dtype=np.float64)
    max_opening = gripper.max_opening
    box_min, box_max = bounds[0, :2], bounds[1, :2]
    center = (box_min + box_max) / 2
    half = (box_max - box_min) / 2 + max_opening / 2
    # A grid symmetric about the box centre keeps candidates symmetric for symmetric shapes.
    steps = [
        np.arange(-np.floor(h / params.grid_step), np.floor(h / params.grid_step) + 1) for h in half
    ]
    gx, gy = np.meshgrid(
        center[0] + steps[0] * params.grid_step,
        center[1] + steps[1] * params.grid_step,
        indexing="ij",
    )
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    angles = angle_set(params.n_angles)
    xy = np.repeat(grid, len(angles), axis=0)
    phis = np.tile(angles, len(grid))
    half_axis = (max_opening / 2) * np.stack([np.cos(phis), np.sin(phis)], axis=1)
    keep = segments_meet_box(xy - half_axis, xy + half_axis, box_min, box_max)
    z = grasp_height(float(bounds[1, 2]), params, gripper)
    centers = np.column_stack([xy[keep], np.full(int(keep.sum()), z)])
    return Candidates(centers=centers, phis=phis[keep])


def grasp_distances(
    centers: np.ndarray, phis: np.ndarray, center: np.ndarray, phi: float, lever: float
) -> np.ndarray:
    """(n,) distances of n grasps from one: ``sqrt(|c_a - c_b|^2 + (lever * dphi)^2)``, with
    ``dphi`` the angle between the closing axes (an axis turned by pi is the same grasp)."""
    turn = np.abs(phis - phi) % np.pi
    turn = np.minimum(turn, np.pi - turn)
    return np.sqrt(np.sum((centers - center) ** 2, axis=1) + (lever * turn) ** 2)


def diverse_subset(
    centers: np.ndarray,
    phis: np.ndarray,
    budget: int,
    lever: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Up to ``budget`` grasps spread evenly over position and angle (Poisson-disk sampling).

    The grasps are visited in a random order and one is taken when it lies more than ``d``
    from every grasp taken before (``grasp_distances``; ``lever``, m per radian, makes 1 cm
    and the turn that moves a finger tip by 1 cm weigh alike); ``d`` is the largest spacing
    at which such a pass takes twice the budget (bisection), and the first ``budget`` it
    took are chosen. Unlike farthest-point sampling or a maximal packing, which take the
    outermost grasps first, this covers the interior as evenly as the edges.

    Parameters
    ----------
    centers : (n, 3) float64, metres
    phis : (n,) float64, radians
    budget : int, how many to choose (all n when n <= budget)

    Returns
    -------
    chosen : (min(n, budget),) int64, indices into the n grasps
    """
    n = len(centers)
    if n <= budget:
        return np.arange(n, dtype=np.int64)
    centers = np.asarray(centers, np.float64)
    phis = np.asarray(phis, np.float64)
    order = rng.permutation(n)

    def spaced(spacing: float, wanted: int) -> list[int]:
        taken: list[int] = []
        nearest = np.full(n, np.inf)
        for i in order:
            if nearest[i] > spacing:
                taken.append(int(i))
                if len(taken) == wanted:
                    break
                nearest = np.minimum(
                    nearest, grasp_distances(centers, phis, centers[i], phis[i], lever)
                )
        return taken

    # The spacing at which the pass would take twice the budget: the first half of such a
    # pass is spread out yet, unlike a maximal packing, not pushed to the edges.
    wanted = min(n, 2 * budget)
    low, high = 0.0, float(np.ptp(centers, axis=0).sum() + lever * np.pi)
    best = spaced(low, wanted)
    for _ in range(12):
        middle = (low + high) / 2
        taken = spaced(middle, wanted)
        if len(taken) == wanted:
            low, best = middle, taken
        else:
            high = middle
    best = best[:budget]
    return np.sort(np.asarray(best, np.int64))
