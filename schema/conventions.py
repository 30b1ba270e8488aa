"""Frames, camera model and grasp projection: the conventions, written once.

World: z up, table top at z = 0, metres. Extrinsics are world-to-camera 4x4 in the OpenCV
convention (x right, y down, z forward); intrinsics are 3x3 in pixels; u is the column,
v the row, and pixel (0, 0) is the centre of the top-left pixel. The image angle of a grasp
is its axis measured from +u towards +v, radians, wrapped to [-pi/2, pi/2).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angles: np.ndarray) -> np.ndarray:
    """Wrap axis angles to [-pi/2, pi/2): a grasp axis has no direction.

    Parameters
    ----------
    angles : (n,) float64, radians

    Returns
    -------
    wrapped : (n,) float64, radians in [-pi/2, pi/2)
    """
    angles = np.asarray(angles, dtype=np.float64)
    return (angles + np.pi / 2) % np.pi - np.pi / 2


def project_points(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into an image.

    Parameters
    ----------
    points : (n, 3) float64, metres, world frame
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention

    Returns
    -------
    uv : (n, 2) float64, pixels (column, row)
    depth : (n,) float64, metres along the camera's z axis
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    camera = points @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    depth = camera[:, 2]
    homogeneous = camera @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = homogeneous[:, :2] / homogeneous[:, 2:3]
    return uv, depth


def project_grasps(
    centers: np.ndarray,
    phis: np.ndarray,
    widths: np.ndarray,
    jaw_size: float,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
) -> dict[str, np.ndarray]:
    """Project planar world grasps into an image (the paper's eq. 2).

    Parameters
    ----------
    centers : (n, 3) float64, metres, grasp centres in the world frame
    phis : (n,) float64, radians, grasp axis from world +x towards +y
    widths : (n,) float64, metres, opening width along the grasp axis
    jaw_size : float, metres, finger width across the grasp axis
    intrinsics : (3, 3) float64, pixels
    extrinsics : (4, 4) float64, world-to-camera, OpenCV convention

    Returns
    -------
    projected : dict of (n,) float64 arrays ``u``, ``v`` (pixels), ``angle`` (radians in
        [-pi/2, pi/2)), ``width_px`` and ``jaw_px`` (pixels) and ``depth`` (metres)
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    phis = np.asarray(phis, dtype=np.float64)
    widths = np.asarray(widths, dtype=np.float64)
    axis = np.stack([np.cos(phis), np.sin(phis), np.zeros_like(phis)], axis=1)
    across = np.stack([-np.sin(phis), np.cos(phis), np.zeros_like(phis)], axis=1)
    half_width = (widths / 2)[:, None] * axis
    half_jaw = (jaw_size / 2) * across
    # The four points project together so one matrix product serves every grasp.
    stacked = np.concatenate(
        [
            centers,
            centers - half_width,
            centers + half_width,
            centers - half_jaw,
            centers + half_jaw,
        ]
    )
    uv, depth = project_points(stacked, intrinsics, extrinsics)
    n = len(centers)
    center_uv, left, right, below, above = (uv[i * n : (i + 1) * n] for i in range(5))
    delta = right - left
    return {
        "u": center_uv[:, 0],
        "v": center_uv[:, 1],
        "angle": wrap_angle(np.arctan2(delta[:, 1], delta[:, 0])),
        "width_px": np.linalg.norm(delta, axis=1),
        "jaw_px": np.linalg.norm(above - below, axis=1),
        "depth": depth[:n],
    }


def grasp_corners(
    u: np.ndarray, v: np.ndarray, angle: np.ndarray, width_px: np.ndarray, jaw_px: np.ndarray
) -> np.ndarray:
    """Corners of image-space grasp rectangles.

    Parameters
    ----------
    u, v : (n,) float64, pixels, rectangle centres
    angle : (n,) float64, radians, grasp axis from +u towards +v
    width_px : (n,) float64, pixels, side along the grasp axis (the opening)
    jaw_px : (n,) float64, pixels, side across the axis (the jaw size)

    Returns
    -------
    corners : (n, 4, 2) float64, pixels (u, v), in order around the rectangle
    """
    angle = np.asarray(angle, dtype=np.float64)
    axis = np.stack([np.cos(angle), np.sin(angle)], axis=-1) * (np.asarray(width_px) / 2)[:, None]
    across = np.stack([-np.sin(angle), np.cos(angle)], axis=-1) * (np.asarray(jaw_px) / 2)[:, None]
    center = np.stack([u, v], axis=-1)
    return np.stack(
        [
            center - axis - across,
            center + axis - across,
            center + axis + across,
            center - axis + across,
        ],
        axis=1,
    )
