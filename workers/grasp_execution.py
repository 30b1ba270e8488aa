"""Simulated grasp test (the paper's §5.2): execute a predicted image-space grasp in PyBullet.

An object is prepared once as the pipeline prepares it, placed at an in-plane pose on the
table, rendered with the dataset's camera model; a grasp predicted in that image is
back-projected to a world grasp and run as the pipeline's nominal trial.

Conventions (see ``GraspTester.execute``): the grasp plane height follows the sampler's
rule, ``SamplingParams.depth`` below the highest surface seen inside the predicted
rectangle but at most the fingers' reach, never below ``plane_clearance``; the centre and
the axis are the intersections of the pixel rays with that plane; the gripper opens fully,
as in every labelling trial.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gmd.schema.conventions import project_points, wrap_angle
from gmd.workers.corpus import CorpusEntry
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.physics import world_for
from gmd.workers.preparation import PreparedObject
from gmd.workers.rendering import (
    intrinsics_matrix,
    look_at_extrinsics,
    renderer_for,
    sample_cameras,
)
from gmd.workers.sampling import grasp_height


@dataclass(frozen=True)
class InPlanePose:
    """Where the object stands on the table, relative to its prepared resting pose.

    Attributes
    ----------
    yaw : float, radians, rotation about the world z axis through the table centre (the
        prepared object is centred there in xy, so it turns about its own centre)
    offset : (2,) float, metres, then a shift in world x and y
    """

    yaw: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def random(cls, rng: np.random.Generator, max_offset: float = 0.05) -> InPlanePose:
        """A yaw uniform in [-pi, pi) and an offset uniform over a disc of ``max_offset``
        metres radius."""
        yaw = rng.uniform(-np.pi, np.pi)
        radius = max_offset * np.sqrt(rng.uniform(0.0, 1.0))
        direction = rng.uniform(-np.pi, np.pi)
        return cls(
            float(yaw), (float(radius * np.cos(direction)), float(radius * np.sin(direction)))
        )

    def to_object_frame(self, center: np.ndarray, phi: float) -> np.ndarray:
        """A world grasp at this pose as the same grasp of the object in its prepared pose.

        Parameters
        ----------
        center : (3,) float64, metres, world frame; phi : float, radians, world axis

        Returns
        -------
        grasp : (4,) float64, x, y, z (metres, the prepared object's frame) and phi (radians
            in [-pi/2, pi/2)): the table is level and the pose a turn about z with a shift,
            so the height is unchanged
        """
        x, y = (np.asarray(center[:2], np.float64) - self.offset) @ self.matrix[:2, :2]
        return np.array([x, y, float(center[2]), float(wrap_angle(phi - self.yaw))])

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64, the rigid transform from the prepared pose to this one."""
        cos_y, sin_y = np.cos(self.yaw), np.sin(self.yaw)
        transform = np.eye(4)
        transform[:2, :2] = [[cos_y, -sin_y], [sin_y, cos_y]]
        transform[:2, 3] = self.offset
        return transform


@dataclass
class GraspView:
    """One depth image of the object at a pose: what a grasp detector is given.

    Attributes
    ----------
    depth : (h, w) float32, metres along the camera z axis, 0 where nothing was hit
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention
    pose : InPlanePose, the object's pose in this image (and in the trial)
    """

    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    pose: InPlanePose


@dataclass
class GraspOutcome:
    """What executing one image-space grasp did.

    Attributes
    ----------
    success : bool, the nominal trial's ``sim_success`` (lifted, held by both fingers,
        off the table)
    center : (3,) float64, metres, the world grasp centre that was executed
    phi : float, radians in [-pi/2, pi/2), world axis angle from +x towards +y
    width : float, metres, the predicted opening on the grasp plane (reported only: the
        gripper opens fully)
    top : float, metres, highest surface seen inside the predicted rectangle (0 when
        nothing was seen)
    metrics : dict of float, the trial metrics (``gmd.workers.trials.TRIAL_METRICS``)
    """

    success: bool
    center: np.ndarray
    phi: float
    width: float
    top: float
    metrics: dict[str, float] = field(default_factory=dict)


def pixels_to_plane(
    uv: np.ndarray, height: float, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> np.ndarray:
    """Where pixel rays meet the horizontal plane ``z = height``.

    Parameters
    ----------
    uv : (n, 2) float64, pixels (column, row)
    height : float, metres, world z of the plane
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention

    Returns
    -------
    points : (n, 3) float64, metres, world frame

    Raises
    ------
    ValueError
        when a ray meets the plane behind the camera or not at all.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
    origin = -rotation.T @ translation
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(intrinsics).T @ rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = (height - origin[2]) / rays[:, 2]
    if not np.all(np.isfinite(distance) & (distance > 0)):
        raise ValueError(f"pixel rays do not meet the plane z = {height} m in front of the camera")
    return origin + distance[:, None] * rays


def surface_points(
    depth: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
) -> np.ndarray:
    """World points seen at the given pixels of a depth image (pixels without a hit dropped).

    Parameters
    ----------
    depth : (h, w) float, metres along the camera z axis, 0 = no hit
    rows, cols : (n,) int, pixel indices
    intrinsics : (3, 3) float64; extrinsics : (4, 4) float64, world-to-camera, OpenCV

    Returns
    -------
    points : (k, 3) float64, metres, world frame, k <= n
    """
    z = depth[rows, cols].astype(np.float64)
    hit = z > 0
    pixels = np.column_stack([cols[hit], rows[hit], np.ones(int(hit.sum()))])
    camera = (pixels @ np.linalg.inv(intrinsics).T) * z[hit, None]
    rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
    return (camera - translation) @ rotation


def rectangle_pixels(
    shape: tuple[int, int], u: float, v: float, angle: float, width_px: float, jaw_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the pixels whose centres lie in a grasp rectangle.

    Parameters
    ----------
    shape : (h, w), the image size
    u, v : float, pixels, rectangle centre; angle : float, radians from +u towards +v
    width_px : float, pixels along the axis; jaw_px : float, pixels across it

    Returns
    -------
    rows, cols : (k,) int
    """
    reach = 0.5 * np.hypot(width_px, jaw_px)
    row_range = np.arange(
        max(0, int(np.floor(v - reach))), min(shape[0], int(np.ceil(v + reach)) + 1)
    )
    col_range = np.arange(
        max(0, int(np.floor(u - reach))), min(shape[1], int(np.ceil(u + reach)) + 1)
    )
    rows, cols = (grid.ravel() for grid in np.meshgrid(row_range, col_range, indexing="ij"))
    du, dv = cols - u, rows - v
    along = du * np.cos(angle) + dv * np.sin(angle)
    across = -du * np.sin(angle) + dv * np.cos(angle)
    inside = (np.abs(along) <= width_px / 2) & (np.abs(across) <= jaw_px / 2)
    return rows[inside], cols[inside]


def back_project_grasp(
    u: float,
    v: float,
    angle: float,
    width_px: float,
    height: float,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
) -> tuple[np.ndarray, float, float]:
    """The world grasp on the plane ``z = height`` that projects to an image-space grasp:
    the inverse of ``gmd.schema.conventions.project_grasps`` for a known plane height.

    Parameters
    ----------
    u, v : float, pixels, grasp centre
    angle : float, radians, image axis from +u towards +v
    width_px : float, pixels, opening along the axis
    height : float, metres, world z of the grasp plane
    intrinsics : (3, 3) float64; extrinsics : (4, 4) float64, world-to-camera, OpenCV

    Returns
    -------
    center : (3,) float64, metres, world frame
    phi : float, radians in [-pi/2, pi/2), world axis from +x towards +y
    width : float, metres, the opening's length on the plane
    """
    direction = np.array([np.cos(angle), np.sin(angle)])
    center_uv = np.array([u, v], np.float64)
    # A degenerate (sub-pixel) opening still has an axis: measure it over one pixel.
    reach = 0.5 * max(float(width_px), 1.0)
    # The axis is measured between the ends' back-projections, as project_grasps measures
    # it between the ends' projections: under perspective these agree, a fixed image
    # direction through another point would not.
    center, left, right = pixels_to_plane(
        np.stack([center_uv, center_uv - reach * direction, center_uv + reach * direction]),
        height,
        intrinsics,
        extrinsics,
    )
    delta = right - left
    phi = float(wrap_angle(np.arctan2(delta[1], delta[0])))
    width = float(np.linalg.norm(delta)) * float(width_px) / (2 * reach)
    return center, phi, width


def image_grasp_to_world(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    u: float,
    v: float,
    angle: float,
    width_px: float,
    params: JobParams,
    jaw_px: float | None = None,
) -> tuple[np.ndarray, float, float, float]:
    """The world grasp for an image-space grasp predicted in a depth image, by the rules
    ``GraspTester.execute`` states (the grasp plane below the highest surface seen in the
    rectangle, as the sampler places it).

    Returns
    -------
    center : (3,) float64, metres, world frame, on the grasp plane
    phi : float, radians in [-pi/2, pi/2), the world axis
    width : float, metres, the predicted opening on the plane
    top : float, metres, the highest surface seen inside the rectangle (0: none)
    """
    gripper = params.gripper
    center_uv = np.array([[u, v]], np.float64)
    if jaw_px is None:
        on_table = pixels_to_plane(center_uv, 0.0, intrinsics, extrinsics)
        table_depth = project_points(on_table, intrinsics, extrinsics)[1][0]
        jaw_px = gripper.finger_width * intrinsics[0, 0] / table_depth
    rows, cols = rectangle_pixels(depth.shape, u, v, angle, width_px, jaw_px)
    seen = surface_points(depth, rows, cols, intrinsics, extrinsics)
    top = float(max(0.0, seen[:, 2].max())) if len(seen) else 0.0
    height = grasp_height(top, params.sampling, gripper)
    center, phi, width = back_project_grasp(u, v, angle, width_px, height, intrinsics, extrinsics)
    return center, phi, width, top


class GraspTester:
    """Executes predicted image-space grasps on one object, prepared as a job prepares it.

    Parameters
    ----------
    entry : CorpusEntry, the object
    params : JobParams, the gripper, preparation, sampling (grasp plane rule), trial and
        camera parameters; a dataset's own ``JobParams`` tests it as it was labelled
    cache_dir : Path, the preparation cache root (as ``process_object`` takes it); by
        default ``$GMD_CACHE_DIR``

    Raises
    ------
    MeshRejected
        when the object cannot be loaded or prepared.
    """

    def __init__(
        self, entry: CorpusEntry, params: JobParams = JobParams(), cache_dir: Path | None = None
    ):
        self.entry = entry
        self.params = params
        # The project's own test objects: prepared in this process, not in a sandbox.
        self.prepared: PreparedObject = prepare_entry(
            entry, params, cache_dir, sandboxed=False
        ).prepared

    def placed_mesh(self, pose: InPlanePose = InPlanePose()):
        """trimesh.Trimesh, the object's surface in the world at ``pose``."""
        return self.prepared.mesh.copy().apply_transform(pose.matrix)

    def look_at(self) -> np.ndarray:
        """(3,) float64, metres: the point every camera looks at, over the table centre at
        the object's mid-height (where the dataset's cameras look), whatever its pose."""
        return np.array([0.0, 0.0, self.prepared.mesh.bounds.mean(axis=0)[2]])

    def view(
        self, pose: InPlanePose = InPlanePose(), rng: np.random.Generator | None = None
    ) -> GraspView:
        """A depth image of the object at ``pose`` with the dataset's camera model.

        Without ``rng`` the camera looks straight down from the middle of the dataset's
        distance range (roll 0); with it, one viewpoint is drawn as the dataset draws them
        (``sample_cameras``). Either way the camera stays put while the object moves.
        """
        camera = self.params.camera
        if rng is None:
            target = self.look_at()
            position = target + [0.0, 0.0, float(np.mean(camera.distance))]
            extrinsics = look_at_extrinsics(position, target, roll=0.0)
            intrinsics = intrinsics_matrix(camera)
        else:
            one = dataclasses.replace(camera, n_views=1)
            many_intrinsics, many_extrinsics = sample_cameras(self.look_at(), rng, one)
            intrinsics, extrinsics = many_intrinsics[0], many_extrinsics[0]
        renderer = renderer_for(camera.width, camera.height)
        depth = renderer.render(
            self.placed_mesh(pose), intrinsics[None], extrinsics[None], camera.table_size
        )[0]
        return GraspView(depth, intrinsics, extrinsics, pose)

    def object_center(self, pose: InPlanePose = InPlanePose()) -> np.ndarray:
        """(3,) float64, metres: the centre of the object's bounding box at ``pose``, at the
        height of the grasp plane the sampler would choose for it."""
        bounds = self.prepared.mesh.bounds
        center = np.append(bounds.mean(axis=0)[:2], 1.0)
        x, y = (pose.matrix[:3, [0, 1, 3]] @ center)[:2]
        return np.array(
            [x, y, grasp_height(float(bounds[1, 2]), self.params.sampling, self.params.gripper)]
        )

    def world_grasp(
        self,
        view: GraspView,
        u: float,
        v: float,
        angle: float,
        width_px: float,
        jaw_px: float | None = None,
    ) -> tuple[np.ndarray, float, float, float]:
        """The world grasp ``execute`` runs for an image-space grasp (``image_grasp_to_world``)."""
        return image_grasp_to_world(
            view.depth, view.intrinsics, view.extrinsics, u, v, angle, width_px, self.params, jaw_px
        )

    def execute(
        self,
        view: GraspView,
        u: float,
        v: float,
        angle: float,
        width_px: float,
        jaw_px: float | None = None,
    ) -> GraspOutcome:
        """Run an image-space grasp predicted in ``view`` as the pipeline's nominal trial.

        The grasp plane height follows the sampler (``gmd.workers.sampling.grasp_height``):
        ``params.sampling.depth`` below the top (at most the gripper's reach less the
        margin), never below ``plane_clearance``. The top is
        the highest world point the depth image shows inside the predicted rectangle, the
        analogue of the object's top the sampler uses (0, the table, where it shows
        nothing). The centre and the axis are where the pixel rays meet that plane, so a
        grasp of the dataset, projected by ``project_grasps``, comes back as itself. The
        gripper opens to its maximum before closing, as in every labelling trial; the
        predicted width only bounds the rectangle and is reported.

        Parameters
        ----------
        view : GraspView, the image the grasp was predicted in (and the object's pose)
        u, v : float, pixels, grasp centre
        angle : float, radians, image axis from +u towards +v
        width_px : float, pixels, predicted opening along the axis
        jaw_px : float, pixels across the axis; by default the gripper's finger width seen
            at the table under the centre

        Returns
        -------
        outcome : GraspOutcome
        """
        center, phi, width, top = self.world_grasp(view, u, v, angle, width_px, jaw_px)
        world = world_for(self.params.gripper)
        body_pose = view.pose.matrix @ self.prepared.body_pose
        collision, mass = self.prepared.collision_path, self.prepared.mass
        # Trials restore a saved state: the object is reloaded only when its pose changes.
        if not world.holds(collision, mass, body_pose):
            world.load_object(collision, mass, body_pose)
        results = world.run_trials(center[None], np.array([phi]), self.params.trial)
        metrics = {name: float(values[0]) for name, values in results.items()}
        return GraspOutcome(
            success=metrics["sim_success"] == 1.0,
            center=center,
            phi=phi,
            width=width,
            top=top,
            metrics=metrics,
        )
