"""Cluttered scenes: objects of a corpus dropped together onto the table and settled.

A scene is drawn from the job's seed and its index: how many objects (within the job's
range), which ones, where over the table and how turned. They are dropped at once in
PyBullet (the trials' engine and settings) and settle on the table and on each other. The
scene's record keeps its objects' ids and each one's settled transform, so the record
rebuilds the scene exactly, with no simulation: a resumed job, a preview and the judge see
the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from gmd.workers.corpus import CorpusEntry
from gmd.workers.gripper import GripperSpec
from gmd.workers.physics import world_for
from gmd.workers.preparation import PreparedObject
from gmd.workers.rendering import CameraParams, renderer_for, sample_cameras
from gmd.workers.scene_draws import object_rng, scene_id


@dataclass(frozen=True)
class SceneLayout:
    """How a scene's objects are dropped.

    Attributes
    ----------
    spread : m, radius of the disk over the table centre that their centres start above
    drop_gap : m, vertical room between one object's start and the next one's
    settle_seconds : s of simulation after the drop, at least
    rest_speed : m/s, an object slower than this has come to rest
    max_settle_seconds : s, when the simulation stops even if something still moves
    """

    spread: float = 0.08
    drop_gap: float = 0.01
    settle_seconds: float = 1.5
    rest_speed: float = 0.005
    max_settle_seconds: float = 6.0


@dataclass(frozen=True)
class Scene:
    """A settled scene, as recorded.

    Attributes
    ----------
    scene_id : str, ``scene-<index>``
    seed : int, the job's seed it was drawn with
    object_ids : the corpus objects it holds, in drop order (an object appears once)
    transforms : (n, 4, 4) float64, each object's prepared mesh (resting alone at the table
        centre) to where it settled in the scene
    resting : (n,) bool, whether each object had come to rest when the settling ended
    """

    scene_id: str
    seed: int
    object_ids: tuple[str, ...]
    transforms: np.ndarray
    resting: np.ndarray

    def to_record(self) -> dict[str, Any]:
        """A JSON-ready record that ``from_record`` turns back into this scene, exactly."""
        return {
            "scene_id": self.scene_id,
            "seed": self.seed,
            "object_ids": list(self.object_ids),
            # float64 printed by repr round-trips exactly through JSON.
            "transforms": self.transforms.tolist(),
            "resting": self.resting.tolist(),
        }

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> Scene:
        transforms = np.asarray(record["transforms"], np.float64).reshape(-1, 4, 4)
        ids = tuple(record["object_ids"])
        if len(ids) != len(transforms) or len(set(ids)) != len(ids):
            raise ValueError("a scene record needs one transform per distinct object")
        resting = np.asarray(record["resting"], bool)
        return cls(record["scene_id"], int(record["seed"]), ids, transforms, resting)

    def meshes(self, prepared: list[PreparedObject]) -> list[trimesh.Trimesh]:
        """Each object's mesh where it lies in the scene (``prepared`` in object order)."""
        if len(prepared) != len(self.object_ids):
            raise ValueError(f"{self.scene_id} holds {len(self.object_ids)} objects")
        return [
            item.mesh.copy().apply_transform(transform)
            for item, transform in zip(prepared, self.transforms, strict=True)
        ]


def drop_poses(
    prepared: list[PreparedObject], rng: np.random.Generator, layout: SceneLayout
) -> list[np.ndarray]:
    """Start poses of the objects' collision frames (centred on their centres of mass):
    turned at random, over a disk of ``layout.spread``, one above the other with room
    between their bounding spheres, so no two start interpenetrating."""
    poses, floor = [], 0.0
    for item in prepared:
        radius = float(np.max(np.linalg.norm(item.mesh.vertices - item.com, axis=1)))
        angle, distance = rng.uniform(-np.pi, np.pi), layout.spread * np.sqrt(rng.uniform())
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(rng=rng).as_matrix()
        pose[:3, 3] = [
            distance * np.cos(angle),
            distance * np.sin(angle),
            floor + radius + layout.drop_gap,
        ]
        floor += 2 * radius + layout.drop_gap
        poses.append(pose)
    return poses


def settle_scene(
    index: int,
    seed: int,
    entries: list[CorpusEntry],
    prepared: list[PreparedObject],
    gripper: GripperSpec,
    layout: SceneLayout = SceneLayout(),
) -> Scene:
    """Drop ``prepared`` (the objects of ``entries``, in order) and record the settled
    scene. The same arguments give the same scene: the poses are drawn from the seed and
    the index, and the world is built afresh."""
    rng = object_rng(seed, f"{scene_id(index)}\0drop")
    starts = drop_poses(prepared, rng, layout)
    bodies = [
        (item.collision_path, item.mass, start)
        for item, start in zip(prepared, starts, strict=True)
    ]
    rest, speeds = world_for(gripper).settle_together(
        bodies, layout.settle_seconds, layout.rest_speed, layout.max_settle_seconds
    )
    # The prepared mesh lies where its collision frame is at body_pose: mesh -> frame ->
    # the settled frame.
    transforms = np.stack(
        [pose @ np.linalg.inv(item.body_pose) for pose, item in zip(rest, prepared, strict=True)]
    )
    ids = tuple(entry.object_id for entry in entries)
    return Scene(scene_id(index), seed, ids, transforms, speeds < layout.rest_speed)


def resettle(
    prepared: list[PreparedObject],
    transforms: np.ndarray,
    gripper: GripperSpec,
    layout: SceneLayout = SceneLayout(),
) -> tuple[np.ndarray, np.ndarray]:
    """Where objects lying at ``transforms`` (as ``Scene.transforms``) come to rest once
    the world changed under them (an object taken away): they settle together from there.

    Returns
    -------
    transforms : (n, 4, 4) float64, as ``Scene.transforms``
    resting : (n,) bool
    """
    bodies = [
        (item.collision_path, item.mass, transform @ item.body_pose)
        for item, transform in zip(prepared, transforms, strict=True)
    ]
    rest, speeds = world_for(gripper).settle_together(
        bodies, layout.settle_seconds, layout.rest_speed, layout.max_settle_seconds
    )
    settled = [
        pose @ np.linalg.inv(item.body_pose) for pose, item in zip(rest, prepared, strict=True)
    ]
    return np.stack(settled).reshape(-1, 4, 4), speeds < layout.rest_speed


@dataclass(frozen=True)
class SceneImages:
    """A scene's depth images, instance masks and cameras.

    Attributes
    ----------
    depth : (v, h, w) float32, metres along the camera z axis, 0 where nothing was hit
    instance : (v, h, w) uint8, 1 + the object's index in the scene, 0 for the table
    intrinsics : (v, 3, 3) float64, pixels
    extrinsics : (v, 4, 4) float64, world-to-camera, OpenCV convention
    """

    depth: np.ndarray
    instance: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray

    def visible(self, min_pixels: int = 1) -> np.ndarray:
        """(v, n) bool: whether each object shows in each view with at least
        ``min_pixels`` pixels (``n``, the highest index seen, may be below the scene's)."""
        counts = [np.bincount(view.ravel(), minlength=256)[1:] for view in self.instance]
        return np.stack(counts) >= min_pixels


def render_scene(
    meshes: list[trimesh.Trimesh], rng: np.random.Generator, camera: CameraParams
) -> SceneImages:
    """Depth and instance masks of a scene from the job's random viewpoints around the
    objects' centre."""
    centre = np.mean([mesh.bounds.mean(axis=0) for mesh in meshes], axis=0)
    intrinsics, extrinsics = sample_cameras(centre, rng, camera)
    renderer = renderer_for(camera.width, camera.height)
    depth, instance = renderer.render_scene(meshes, intrinsics, extrinsics, camera.table_size)
    return SceneImages(depth, instance, intrinsics, extrinsics)


def in_approach(points: np.ndarray, grasp: dict[str, float], gripper: GripperSpec) -> np.ndarray:
    """(n,) bool: which ``points`` (world, metres) lie in what the open hand sweeps coming
    straight down onto ``grasp`` (``x``, ``y``, ``z``, ``phi``): a column above each finger
    from its tip up, and one above the palm from its underside up. On the geometry alone,
    apart from PyBullet and from the clearance metric."""
    c, s = np.cos(grasp["phi"]), np.sin(grasp["phi"])
    local = np.asarray(points, np.float64) - [grasp["x"], grasp["y"], grasp["z"]]
    x = local[:, 0] * c + local[:, 1] * s
    y = -local[:, 0] * s + local[:, 1] * c
    z = local[:, 2]
    half, t, w = gripper.max_opening / 2, gripper.finger_thickness, gripper.finger_width
    fingers = (np.abs(np.abs(x) - (half + t / 2)) <= t / 2) & (np.abs(y) <= w / 2)
    fingers &= z >= -gripper.tip_depth
    length, across, _ = gripper.palm_size
    palm = (np.abs(x) <= length / 2) & (np.abs(y) <= across / 2) & (z >= gripper.reach)
    return fingers | palm


def surface_samples(mesh: trimesh.Trimesh, count: int = 20000, seed: int = 0) -> np.ndarray:
    """(count + v, 3): points drawn on ``mesh``'s surface, and its vertices."""
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.vstack([samples, mesh.vertices])
