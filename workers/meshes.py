"""Load object meshes (OBJ, STL, PLY, GLB, OFF, or a URDF's mesh) and reject unusable ones.

Every rejection raises ``MeshRejected`` with a reason a person can act on; the pipeline
records it for that object and goes on with the others.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import defusedxml.ElementTree as SafeET
import numpy as np
import trimesh
from defusedxml import DefusedXmlException

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
CORPUS_SUFFIXES = (*MESH_SUFFIXES, ".urdf")


class MeshRejected(ValueError):
    """The object cannot be used; the message is the reason recorded for it."""


@dataclass(frozen=True)
class LoadLimits:
    max_faces: int = 300_000
    min_extent: float = 1e-3
    max_extent: float = 2.0  # metres: larger than the table is not a graspable object
    max_file_bytes: int = 256 * 1024 * 1024  # refused before it is parsed
    # Loading and preparing one object runs in a sandbox process with these limits.
    sandbox_seconds: float = 300.0
    sandbox_memory_bytes: int = 4 * 1024**3
    # Wall time of a whole object in its worker, enforced there (outside the sandbox); at
    # the paper's density an object takes minutes, an exhaustive one up to an hour here.
    object_seconds: float = 7200.0


def parse_urdf(path: Path):
    """The URDF's XML root. DOCTYPEs, entities and external references are refused: a URDF
    needs none, and entities could read other files or expand without bound."""
    try:
        return SafeET.parse(path, forbid_dtd=True).getroot()
    except DefusedXmlException as error:
        raise MeshRejected(
            f"URDF declares a DOCTYPE or entity ({type(error).__name__}); refused"
        ) from None
    except SafeET.ParseError as error:
        raise MeshRejected(f"URDF is not valid XML: {error}") from None


def _declared_faces(path: Path) -> int | None:
    """Face count a binary STL or a PLY declares in its header, read before parsing, so a
    huge mesh is refused without loading it."""
    suffix = path.suffix.lower()
    with open(path, "rb") as handle:
        head = handle.read(4096)
    if suffix == ".stl" and not head[:5].lower() == b"solid" and len(head) >= 84:
        return struct.unpack("<I", head[80:84])[0]
    if suffix == ".ply":
        found = re.search(rb"element\s+face\s+(\d+)", head)
        return int(found.group(1)) if found else None
    return None


@dataclass
class LoadedMesh:
    mesh: trimesh.Trimesh  # noqa: F821 - imported lazily
    source: str
    content_hash: str
    urdf_scale: np.ndarray


def content_hash(path: Path, scale: np.ndarray) -> str:
    digest = hashlib.sha256(path.read_bytes())
    digest.update(np.asarray(scale, np.float64).tobytes())
    return digest.hexdigest()


def _urdf_mesh(path: Path) -> tuple[Path, np.ndarray]:
    """The first link's visual (else collision) mesh of a URDF and its scale."""
    root = parse_urdf(path)
    for tag in ("visual", "collision"):
        for element in root.iter(tag):
            mesh = element.find("geometry/mesh")
            if mesh is None or not mesh.get("filename"):
                continue
            filename = mesh.get("filename")
            if "://" in filename or Path(filename).is_absolute():
                raise MeshRejected(f"URDF mesh path {filename!r} is not relative to the URDF")
            mesh_path = (path.parent / filename).resolve()
            if path.parent.resolve() not in mesh_path.parents:
                raise MeshRejected(f"URDF mesh path {filename!r} leaves the URDF's folder")
            scale = np.array([float(s) for s in (mesh.get("scale") or "1 1 1").split()])
            if scale.shape != (3,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
                raise MeshRejected(
                    f"URDF mesh scale {mesh.get('scale')!r} is not 3 positive numbers"
                )
            return mesh_path, scale
    raise MeshRejected("URDF has no mesh geometry")


def load_mesh(path: str | Path, limits: LoadLimits = LoadLimits()) -> LoadedMesh:
    """Load one corpus entry as a single triangle mesh, scaled by its URDF scale.

    Raises
    ------
    MeshRejected
        when the file is missing, unreadable, empty, non-finite, too large or too small,
        has too many faces, or has no volume.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshRejected(f"file not found: {path.name}")
    scale = np.ones(3)
    mesh_path = path
    if path.suffix.lower() == ".urdf":
        mesh_path, scale = _urdf_mesh(path)
        if not mesh_path.is_file():
            raise MeshRejected(f"URDF mesh file not found: {mesh_path.name}")
    if mesh_path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshRejected(f"unsupported mesh format {mesh_path.suffix!r}")
    size = mesh_path.stat().st_size
    if size == 0:
        raise MeshRejected("mesh file is empty")
    if size > limits.max_file_bytes:
        raise MeshRejected(f"mesh file is {size} bytes, more than {limits.max_file_bytes}")
    declared = _declared_faces(mesh_path)
    if declared is not None and declared > limits.max_faces:
        raise MeshRejected(f"mesh declares {declared} faces, more than {limits.max_faces}")
    try:
        # trimesh's resolver keeps referenced files (materials, glTF buffers) inside the
        # mesh's folder; anything pointing elsewhere fails to load.
        loaded = trimesh.load(mesh_path, force="mesh", process=False, skip_materials=True)
    except MemoryError:
        raise  # the sandbox's memory limit: reported as such, not as a parse error
    except Exception as error:  # trimesh raises many types for corrupt files
        raise MeshRejected(f"cannot parse mesh: {type(error).__name__}: {error}"[:300]) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshRejected("mesh has no faces")
    if len(loaded.faces) > limits.max_faces:
        raise MeshRejected(f"mesh has {len(loaded.faces)} faces, more than {limits.max_faces}")
    if not np.all(np.isfinite(loaded.vertices)):
        raise MeshRejected("mesh has NaN or infinite vertices")
    mesh = trimesh.Trimesh(loaded.vertices * scale, loaded.faces, process=True)
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise MeshRejected("mesh has only degenerate faces")
    extent = float(np.max(mesh.extents))
    if extent > limits.max_extent:
        raise MeshRejected(f"mesh is {extent:.3g} m across, larger than {limits.max_extent} m")
    if extent < limits.min_extent:
        raise MeshRejected(f"mesh is {extent:.3g} m across, smaller than {limits.min_extent} m")
    try:
        # A flat mesh has zero volume; trimesh then divides by it for the centre of mass.
        with np.errstate(divide="ignore", invalid="ignore"):
            hull_volume = float(mesh.convex_hull.volume)
    except Exception:  # qhull fails on flat and collinear inputs
        hull_volume = 0.0
    if hull_volume < (limits.min_extent**3):
        raise MeshRejected("mesh has zero volume (flat or degenerate)")
    return LoadedMesh(mesh, str(path), content_hash(mesh_path, scale), scale)


def resting_rotation(mesh) -> np.ndarray:
    """(4, 4) float64, the rotation into the mesh's most probable stable pose (no
    translation); the identity where the pose cannot be computed."""
    try:
        transforms, probabilities = trimesh.poses.compute_stable_poses(mesh, n_samples=1)
        rest = transforms[int(np.argmax(probabilities))]
    except Exception:  # qhull or the sampler can fail on thin shapes; fall back to as-is
        rest = np.eye(4)
    rest = rest.copy()
    rest[:3, 3] = 0.0
    return rest
