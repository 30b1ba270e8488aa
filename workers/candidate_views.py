"""Pictures of one grasp candidate for a human: an oblique view and a top view of the object
with the open gripper's jaws drawn, shaded from rendered depth.

The labelling page shows these; depth is shaded by its surface normals so shape reads
without colour textures, which the corpus meshes mostly lack.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from gmd.schema.conventions import project_points
from gmd.workers.gripper import GripperSpec

OBJECT_COLOUR = np.array([230.0, 170.0, 90.0])
TABLE_COLOUR = np.array([200.0, 205.0, 215.0])
OPEN_JAW = (40, 110, 230)  # where the fingers come down, fully open
CONTACT = (30, 170, 60)  # the closing line between the predicted contacts
FOV_DEG = 40.0


def shade_depth(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8: Lambert shading of the surface the depth image sees, the object
    (more than 2 mm above the table) in a warm colour, the table grey, no hit black."""
    h, w = depth.shape
    rows, cols = np.indices((h, w))
    rays = np.linalg.inv(intrinsics) @ np.stack([cols.ravel(), rows.ravel(), np.ones(h * w)])
    camera_points = (rays * depth.ravel()).T
    camera_to_world = np.linalg.inv(extrinsics)
    world = (camera_points @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]).reshape(h, w, 3)
    d_row, d_col = np.gradient(world, axis=(0, 1))
    normals = np.cross(d_col, d_row)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True) + 1e-12
    # Normals point towards the camera, so the shading does not depend on winding.
    to_camera = camera_to_world[:3, 3] - world
    flip = np.sign(np.einsum("ijk,ijk->ij", normals, to_camera))[..., None]
    light = np.array([0.3, -0.4, 0.87])
    lambert = np.clip(np.einsum("ijk,k->ij", normals * flip, light / np.linalg.norm(light)), 0, 1)
    base = np.where((world[..., 2] > 0.002)[..., None], OBJECT_COLOUR, TABLE_COLOUR)
    image = base * (0.35 + 0.65 * lambert[..., None])
    image[depth <= 0] = 0
    return image.clip(0, 255).astype(np.uint8)


def _extrinsics(position: np.ndarray, forward: np.ndarray, right: np.ndarray) -> np.ndarray:
    """World-to-camera (OpenCV) 4x4 from the camera's position, viewing and right axes."""
    forward = forward / np.linalg.norm(forward)
    right = right / np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = rotation
    extrinsics[:3, 3] = -rotation @ position
    return extrinsics


def candidate_cameras(
    target: np.ndarray, phi: float, size: int, distance: float = 0.32
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Intrinsics and extrinsics of the two views, both with the closing axis left to right:
    ``oblique`` looks down 45 degrees from across the axis, upright (the table at the
    bottom), so the jaws stand side by side; ``top`` looks straight down."""
    focal = (size / 2) / np.tan(np.radians(FOV_DEG) / 2)
    K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1.0]])
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    across = np.array([-np.sin(phi), np.cos(phi), 0.0])
    oblique = target + distance * (np.cos(np.pi / 4) * across + [0, 0, np.sin(np.pi / 4)])
    forward = target - oblique
    # Right = forward x up keeps the image upright: its down axis has a negative world z.
    right = np.cross(forward, [0.0, 0.0, 1.0])
    top = target + [0, 0, distance]
    return {
        "oblique": (K, _extrinsics(oblique, forward, right)),
        "top": (K, _extrinsics(top, np.array([0.0, 0.0, -1.0]), axis)),
    }


def jaw_outlines(
    center: np.ndarray, phi: float, gripper: GripperSpec
) -> tuple[np.ndarray, np.ndarray]:
    """(2, 8, 3) corners of the two open finger plates (boxes from the grasp plane up the
    finger length), world frame, metres; and (2, 3) the plates' inner face centres."""
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    across = np.array([-np.sin(phi), np.cos(phi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    plates, faces = [], []
    for side in (-1, 1):
        inner = center + side * axis * gripper.max_opening / 2
        outer = inner + side * axis * gripper.finger_thickness
        corners = [
            base + s * across * gripper.finger_width / 2 + lift * up * gripper.finger_length
            for base in (inner, outer)
            for s in (-1, 1)
            for lift in (0, 1)
        ]
        plates.append(corners)
        faces.append(inner)
    return np.asarray(plates), np.asarray(faces)


# Edges of a box whose corners are ordered (base, side, lift) as in ``jaw_outlines``.
BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def candidate_views(
    mesh,
    center: np.ndarray,
    phi: float,
    width: float | None,
    gripper: GripperSpec,
    renderer,
    size: int = 360,
) -> dict:
    """PIL images ``oblique`` and ``top`` of ``mesh`` with the candidate drawn.

    Parameters
    ----------
    mesh : trimesh.Trimesh, the prepared object in the world frame
    center : (3,) float64, metres, the grasp centre on its grasp plane
    phi : float, radians, the closing axis from world +x towards +y
    width : float or None, metres, distance between the predicted contacts (drawn as a line)
    gripper : the gripper whose open jaws are drawn
    renderer : a ``DepthRenderer`` of ``size`` x ``size`` used from this thread
    """
    center = np.asarray(center, np.float64)
    target = np.array([center[0], center[1], max(center[2], mesh.bounds[1, 2] / 2)])
    cameras = candidate_cameras(target, phi, size)
    names = list(cameras)
    depths = renderer.render(
        mesh,
        np.stack([cameras[n][0] for n in names]),
        np.stack([cameras[n][1] for n in names]),
    )
    plates, _ = jaw_outlines(center, phi, gripper)
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    views = {}
    for name, depth in zip(names, depths, strict=True):
        K, E = cameras[name]
        image = Image.fromarray(shade_depth(depth, K, E))
        draw = ImageDraw.Draw(image)
        for plate in plates:
            uv, _ = project_points(plate, K, E)
            for a, b in BOX_EDGES:
                draw.line([tuple(uv[a]), tuple(uv[b])], fill=OPEN_JAW, width=2)
        if width is not None and np.isfinite(width):
            ends = np.stack([center - axis * width / 2, center + axis * width / 2])
            uv, _ = project_points(ends, K, E)
            draw.line([tuple(uv[0]), tuple(uv[1])], fill=CONTACT, width=3)
            for point in uv:
                draw.ellipse([*(point - 4), *(point + 4)], outline=CONTACT, width=2)
        views[name] = image
    return views
