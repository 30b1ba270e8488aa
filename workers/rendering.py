"""Depth images of an object on the table from random near-vertical viewpoints (pyrender, EGL).

Cameras look at the object from at most ``max_inclination`` off vertical with a random roll;
intrinsics and extrinsics follow the conventions of ``gmd.schema.conventions``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache

import numpy as np
import trimesh

from gmd.workers.job import JOB_DEFAULTS

# EGL is the only headless platform pyrender supports without a display; it must be chosen
# before PyOpenGL is first imported anywhere in the process.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@dataclass(frozen=True)
class CameraParams:
    # Views and image size are job options: their defaults are the spec's.
    n_views: int = JOB_DEFAULTS.views
    width: int = JOB_DEFAULTS.image_size
    height: int = JOB_DEFAULTS.image_size
    fov_deg: float = 45.0  # vertical field of view
    distance: tuple[float, float] = (0.45, 0.60)  # m from the look-at point
    max_inclination_deg: float = 10.0
    look_jitter: float = 0.01  # m, random offset of the look-at point
    table_size: float = 1.0  # m, side of the square table top drawn in the images


def intrinsics_matrix(params: CameraParams) -> np.ndarray:
    """(3, 3) float64, pixels: square pixels, principal point at the image centre."""
    focal = (params.height / 2) / np.tan(np.radians(params.fov_deg) / 2)
    return np.array(
        [[focal, 0.0, (params.width - 1) / 2], [0.0, focal, (params.height - 1) / 2], [0, 0, 1]]
    )


def look_at_extrinsics(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera (OpenCV) 4x4 for a camera at ``position`` looking at ``target``."""
    forward = target - position
    forward /= np.linalg.norm(forward)
    # Any reference not parallel to the viewing direction gives a right-handed frame.
    reference = np.array([1.0, 0.0, 0.0]) if abs(forward[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, reference)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    cos_r, sin_r = np.cos(roll), np.sin(roll)
    right, down = cos_r * right + sin_r * down, -sin_r * right + cos_r * down
    rotation = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = rotation
    extrinsics[:3, 3] = -rotation @ position
    return extrinsics


def sample_cameras(
    target: np.ndarray, rng: np.random.Generator, params: CameraParams = CameraParams()
) -> tuple[np.ndarray, np.ndarray]:
    """Random viewpoints around ``target``.

    Returns
    -------
    intrinsics : (n, 3, 3) float64, pixels
    extrinsics : (n, 4, 4) float64, world-to-camera, OpenCV convention
    """
    n = params.n_views
    inclination = np.radians(params.max_inclination_deg) * np.sqrt(rng.uniform(0, 1, n))
    azimuth = rng.uniform(-np.pi, np.pi, n)
    distance = rng.uniform(*params.distance, n)
    roll = rng.uniform(-np.pi, np.pi, n)
    jitter = np.column_stack([rng.uniform(-1, 1, (n, 2)) * params.look_jitter, np.zeros(n)])
    extrinsics = np.empty((n, 4, 4))
    for i in range(n):
        look = np.asarray(target, np.float64) + jitter[i]
        offset = np.array(
            [
                np.sin(inclination[i]) * np.cos(azimuth[i]),
                np.sin(inclination[i]) * np.sin(azimuth[i]),
                np.cos(inclination[i]),
            ]
        )
        extrinsics[i] = look_at_extrinsics(look + distance[i] * offset, look, roll[i])
    intrinsics = np.repeat(intrinsics_matrix(params)[None], n, axis=0)
    return intrinsics, extrinsics


class DepthRenderer:
    """One offscreen renderer per process, reused for every object.

    Parameters
    ----------
    width, height : int, pixels
    """

    def __init__(self, width: int, height: int):
        if not hasattr(np, "infty"):
            # pyrender 0.1.45 still reads the alias numpy 2 removed (Mesh.bounds).
            setattr(np, "infty", np.inf)  # noqa: B010 - a plain assignment trips NPY201
        try:
            import pyrender
        except ImportError as error:
            raise ImportError("rendering needs the 'pyrender' package and EGL") from error
        self.pyrender = pyrender
        self.width, self.height = width, height
        self.renderer = _offscreen_renderer_class()(width, height)

    def render(
        self, mesh, intrinsics: np.ndarray, extrinsics: np.ndarray, table_size: float = 1.0
    ) -> np.ndarray:
        """Depth images of ``mesh`` on the table.

        Parameters
        ----------
        mesh : trimesh.Trimesh, world frame
        intrinsics : (n, 3, 3) float64, pixels
        extrinsics : (n, 4, 4) float64, world-to-camera, OpenCV convention

        Returns
        -------
        depth : (n, height, width) float32, metres along the camera z axis, 0 for no hit
        """
        return self.render_scene([mesh], intrinsics, extrinsics, table_size, masks=False)[0]

    def render_scene(
        self,
        meshes: list,
        intrinsics: np.ndarray,
        extrinsics: np.ndarray,
        table_size: float = 1.0,
        masks: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Depth images of several meshes on the table, and which mesh each pixel shows.

        Returns
        -------
        depth : (n, height, width) float32, metres along the camera z axis, 0 for no hit
        instance : (n, height, width) uint8, 1 + the index in ``meshes`` of the mesh a pixel
            shows, 0 for the table or nothing; None unless ``masks``
        """
        if len(meshes) > 254:
            raise ValueError("an instance mask holds at most 254 objects")
        pyrender = self.pyrender
        scene = pyrender.Scene()
        # Segmentation colours: the red channel carries 1 + the mesh's index.
        nodes = {
            scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False)): (index + 1, 0, 0)
            for index, mesh in enumerate(meshes)
        }
        table = trimesh.creation.box((table_size, table_size, 0.02))
        table.apply_translation([0, 0, -0.01])
        scene.add(pyrender.Mesh.from_trimesh(table, smooth=False))
        shape = (len(extrinsics), self.height, self.width)
        depth = np.empty(shape, np.float32)
        instance = np.empty(shape, np.uint8) if masks else None
        # OpenCV camera axes (x right, y down, z forward) to OpenGL's (x right, y up, z back).
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        node = None
        for i, (K, E) in enumerate(zip(intrinsics, extrinsics, strict=True)):
            # pyrender measures the principal point from pixel edges, ours is at pixel
            # centres: +0.5 in u. In v a further half pixel is needed: measured, silhouettes
            # otherwise land half a pixel high (tests/test_rendering.py checks both).
            camera = pyrender.IntrinsicsCamera(
                K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 1.0, znear=0.05, zfar=5.0
            )
            pose = np.linalg.inv(E) @ flip
            if node is not None:
                scene.remove_node(node)
            node = scene.add(camera, pose=pose)
            depth[i] = self.renderer.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
            if masks:
                # The table is left out of the map, so it is not drawn: where it is in
                # front (never, from above), an object's colour would show through.
                colour, _ = self.renderer.render(
                    scene, flags=pyrender.RenderFlags.SEG, seg_node_map=nodes
                )
                instance[i] = colour[..., 0]
        return depth, instance

    def close(self) -> None:
        self.renderer.delete()


@cache
def _offscreen_renderer_class() -> type:
    """pyrender's ``OffscreenRenderer``, except that its EGL platform never terminates EGL.

    Every renderer of a process shares one EGL display, and pyrender's EGL platform
    terminates that display when it is deleted or garbage-collected (say a renderer a time
    limit interrupted while it was being made, or the labelling page's, closed with its
    thread), which ends every other renderer's context: their next ``eglMakeCurrent`` fails
    with EGL_BAD_DISPLAY (12296). These destroy their own context only.
    """
    import pyrender
    from pyrender.platforms import egl
    from pyrender.renderer import Renderer

    class SharedDisplayPlatform(egl.EGLPlatform):
        def delete_context(self) -> None:
            from OpenGL.EGL import (
                EGL_NO_CONTEXT,
                EGL_NO_SURFACE,
                eglDestroyContext,
                eglMakeCurrent,
            )

            display, context = self._egl_display, self._egl_context
            self._egl_display = self._egl_context = None
            if display is not None and context is not None:
                eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
                eglDestroyContext(display, context)

    class SharedDisplayRenderer(pyrender.OffscreenRenderer):
        def _create(self) -> None:
            if os.environ.get("PYOPENGL_PLATFORM") != "egl":
                super()._create()  # OSMesa or a display: nothing shared to keep
                return
            device = egl.get_device_by_index(int(os.environ.get("EGL_DEVICE_ID", "0")))
            self._platform = SharedDisplayPlatform(
                self.viewport_width, self.viewport_height, device=device
            )
            self._platform.init_context()
            self._platform.make_current()
            self._renderer = Renderer(self.viewport_width, self.viewport_height)

    return SharedDisplayRenderer


@cache
def renderer_for(width: int, height: int) -> DepthRenderer:
    """This process's renderer for an image size, created on first use."""
    return DepthRenderer(width, height)
