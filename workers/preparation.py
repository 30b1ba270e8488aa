"""Normalise a loaded mesh into a graspable object resting on the table, cached by content.

Steps: most probable stable pose (trimesh), scale to the target size and the gripper's
opening, convex decomposition for collision (PyBullet's VHACD, skipped for convex meshes),
settle in PyBullet, centre in xy, mass from volume and density.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from gmd.schema.files import staged
from gmd.workers.gripper import GripperSpec
from gmd.workers.job import JOB_DEFAULTS
from gmd.workers.meshes import LoadedMesh, MeshRejected, resting_rotation
from gmd.workers.physics import world_for

CACHE_VERSION = "1"


@dataclass(frozen=True)
class PrepareParams:
    # m, longest side of the resting object's bounding box: a job option (the spec's default)
    target_size: float = JOB_DEFAULTS.target_size
    fit_fraction: float = 0.8  # the footprint's short side must fit this share of the opening
    # kg/m^3. Household objects as solids: foams and hollow bodies near 200, woods 400-800,
    # plastics 900-1400. Each object draws its density log-uniformly from this range, fixed
    # by its mesh's content hash, unless ``density`` fixes one for every object.
    density_range: tuple[float, float] = (200.0, 1400.0)
    density: float | None = None
    convex_ratio: float = 0.95  # volume / hull volume above which the mesh counts as convex
    vhacd_resolution: int = 50_000
    settle_seconds: float = 1.5


@dataclass
class PreparedObject:
    """An object ready for sampling, metrics and rendering.

    Attributes
    ----------
    mesh : trimesh.Trimesh, world frame, resting on the table (z >= 0), centred in xy
    scale : float, factor applied to the loaded mesh
    pose : (4, 4) float64, loaded-mesh-to-world transform including the scale
    mass : float, kg
    com : (3,) float64, metres, centre of mass in the world frame
    body_pose : (4, 4) float64, pose in the world of the collision file's frame
    collision_path : str, OBJ of convex parts in a frame centred on the centre of mass
    """

    mesh: trimesh.Trimesh  # noqa: F821
    scale: float
    pose: np.ndarray
    mass: float
    com: np.ndarray
    body_pose: np.ndarray
    collision_path: str
    convex_parts: int


def default_cache_root() -> Path:
    """The cache root when none is given: ``$GMD_CACHE_DIR``, by default ``~/.cache/gmd``.

    The one place the variable is read; the service's ``Settings.cache_dir`` defaults to it.
    """
    return Path(os.environ.get("GMD_CACHE_DIR", Path.home() / ".cache" / "gmd"))


def _cache_key(loaded: LoadedMesh, params: PrepareParams, gripper: GripperSpec) -> str:
    payload = json.dumps(
        [CACHE_VERSION, loaded.content_hash, asdict(params), gripper.max_opening], sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


def _resting_frame(mesh, params: PrepareParams, gripper: GripperSpec) -> tuple[np.ndarray, float]:
    """Rotation into the most probable stable pose and the scale to graspable size: the
    longest side to ``target_size`` (0: the mesh's own size, in metres), then smaller where
    the footprint's short side would not fit ``fit_fraction`` of the opening."""
    rest = resting_rotation(mesh)
    extents = mesh.copy().apply_transform(rest).extents
    scale = params.target_size / float(np.max(extents)) if params.target_size else 1.0
    footprint_short = float(np.min(extents[:2])) * scale
    limit = params.fit_fraction * gripper.max_opening
    if footprint_short > limit:
        scale *= limit / footprint_short
    return rest, scale


def _write_collision(mesh, path: Path, params: PrepareParams, log: Path) -> int:
    """Write the convex parts of ``mesh`` to an OBJ, one object per part; returns the count."""
    hull = mesh.convex_hull
    volume = abs(mesh.volume) if mesh.is_watertight else 0.0
    if volume >= params.convex_ratio * hull.volume:
        hull.export(path)
        return 1
    import pybullet

    source = path.with_suffix(".source.obj")
    mesh.export(source)
    with _quiet_stdout():
        pybullet.vhacd(str(source), str(path), str(log), resolution=params.vhacd_resolution)
    source.unlink()
    if not path.exists():
        raise MeshRejected("convex decomposition produced nothing")
    # VHACD writes one "o" object per convex part; PyBullet makes each a compound child.
    count = sum(1 for line in path.read_text().splitlines() if line.startswith("o "))
    if count == 0:
        raise MeshRejected("convex decomposition produced no parts")
    return count


def prepare_object(
    loaded: LoadedMesh,
    gripper: GripperSpec,
    params: PrepareParams = PrepareParams(),
    cache_dir: Path | None = None,
) -> PreparedObject:
    """Normalise ``loaded`` into a resting, graspable object; reuse a cached result.

    ``cache_dir`` is the cache root (results go under its ``prepared/``); by default
    ``$GMD_CACHE_DIR`` or ``~/.cache/gmd``.

    Raises
    ------
    MeshRejected
        when the object cannot be made to rest on the table.
    """
    cache_dir = Path(cache_dir or default_cache_root()) / "prepared"
    entry = cache_dir / _cache_key(loaded, params, gripper)
    record_path = entry / "prepared.json"
    if not record_path.exists():
        # "keep": another worker may cache the same mesh first; the same key is the same
        # result, so theirs is used.
        with staged(entry, existing="keep") as work:
            density = object_density(loaded.content_hash, params)
            record = _prepare_uncached(
                loaded.mesh, gripper, params, work, world_for(gripper), density
            )
            with open(work / "prepared.json", "w") as handle:
                json.dump(record, handle)
    with open(record_path) as handle:
        record = json.load(handle)
    pose = np.array(record["pose"])
    mesh = loaded.mesh.copy().apply_transform(pose)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return PreparedObject(
        mesh=mesh,
        scale=record["scale"],
        pose=pose,
        mass=record["mass"],
        com=np.array(record["com"]),
        body_pose=np.array(record["body_pose"]),
        collision_path=str(entry / "collision.obj"),
        convex_parts=record["convex_parts"],
    )


def object_density(content_hash: str, params: PrepareParams) -> float:
    """kg/m^3: ``params.density`` where set, else a log-uniform draw from
    ``params.density_range`` fixed by the mesh's content hash (the same mesh, the same mass)."""
    if params.density is not None:
        return params.density
    low, high = params.density_range
    draw = int(content_hash[:12], 16) / float(16**12)
    return float(np.exp(np.log(low) + draw * (np.log(high) - np.log(low))))


def _prepare_uncached(
    mesh, gripper, params: PrepareParams, work: Path, world, density: float
) -> dict:
    rest, scale = _resting_frame(mesh, params, gripper)
    start = np.diag([scale, scale, scale, 1.0]) @ rest
    body = mesh.copy().apply_transform(start)
    # Centre the body on its centre of mass; the collision file and PyBullet use this frame.
    hull = body.convex_hull
    if body.is_watertight and body.volume > 0:
        volume, com = float(body.volume), np.array(body.center_mass)
    else:  # an open mesh has no inside: treat it as its hull
        volume, com = float(hull.volume), np.array(hull.center_mass)
    centred = body.copy().apply_translation(-com)
    parts = _write_collision(centred, work / "collision.obj", params, work / "vhacd.log")
    mass = volume * density
    # Drop from just above the table, resting side down, and let PyBullet confirm the pose.
    drop = np.eye(4)
    drop[:3, 3] = [0.0, 0.0, -body.bounds[0, 2] + 0.002]
    settled = world.settle(
        str(work / "collision.obj"), mass, drop @ _translation(com), params.settle_seconds
    )
    # settled maps the com-centred frame to the world; compose back to the loaded mesh.
    pose = settled @ _translation(-com) @ start
    placed = mesh.copy().apply_transform(pose)
    if not np.all(np.isfinite(placed.vertices)) or placed.bounds[1, 2] < 1e-4:
        raise MeshRejected("object fell through the table while settling")
    shift = np.eye(4)
    center_xy = placed.bounds.mean(axis=0)[:2]
    shift[:3, 3] = [-center_xy[0], -center_xy[1], -placed.bounds[0, 2]]
    pose = shift @ pose
    body_pose = shift @ settled
    return {
        "scale": scale,
        "pose": pose.tolist(),
        "body_pose": body_pose.tolist(),
        "mass": mass,
        "com": body_pose[:3, 3].tolist(),
        "convex_parts": parts,
        "volume": volume,
        "density": density,
    }


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout (VHACD prints its progress there, past Python's sys.stdout)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _translation(offset: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, 3] = offset
    return matrix
