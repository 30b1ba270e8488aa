import numpy as np
import pytest
import trimesh

from gmd.schema.conventions import project_points
from gmd.workers.rendering import (
    CameraParams,
    DepthRenderer,
    intrinsics_matrix,
    look_at_extrinsics,
    renderer_for,
    sample_cameras,
)

from .helpers import box_on_table

PARAMS = CameraParams(width=320, height=240)


def _render(mesh, extrinsics):
    K = intrinsics_matrix(PARAMS)
    renderer = renderer_for(PARAMS.width, PARAMS.height)
    return renderer.render(mesh, K[None], extrinsics[None])[0], K


def test_depth_of_box_top_is_camera_height_minus_box_height():
    height, camera_height = 0.05, 0.6
    E = look_at_extrinsics(np.array([0, 0, camera_height]), np.zeros(3), roll=0.3)
    depth, _ = _render(box_on_table((0.06, 0.06, height)), E)
    center = depth[PARAMS.height // 2, PARAMS.width // 2]
    assert center == pytest.approx(camera_height - height, abs=1e-3)
    # The table fills the corners, at the camera height.
    assert depth[2, 2] == pytest.approx(camera_height, abs=1e-3)


def test_world_points_project_to_the_pixels_the_camera_model_says():
    import shapely

    rng = np.random.default_rng(3)
    # A floating plate: every silhouette edge stands well off the table in depth.
    plate = trimesh.creation.box((0.08, 0.06, 0.004))
    plate.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0, 0, 1]))
    plate.apply_translation([0.03, -0.02, 0.05])
    _, extrinsics = sample_cameras(np.zeros(3), rng, PARAMS)
    cols, rows = np.meshgrid(np.arange(PARAMS.width), np.arange(PARAMS.height))
    for E in extrinsics:
        depth, K = _render(plate, E)
        table_only, _ = _render(trimesh.creation.box((1e-4, 1e-4, 1e-4)), E)
        rendered = np.abs(depth - table_only) > 1e-3
        corner_uv, _ = project_points(plate.vertices, K, E)
        silhouette = shapely.MultiPoint(corner_uv).convex_hull
        # Pixel centres are integers: the covered pixels' centroid and count match the
        # projected silhouette's centroid and area to a fraction of a pixel.
        assert rendered.sum() == pytest.approx(silhouette.area, rel=0.01)
        assert cols[rendered].mean() == pytest.approx(silhouette.centroid.x, abs=0.25)
        assert rows[rendered].mean() == pytest.approx(silhouette.centroid.y, abs=0.25)
        predicted = shapely.contains_xy(silhouette, cols, rows)
        assert (rendered != predicted).sum() < 0.2 * silhouette.length
        # The rendered depth of a top-face pixel is its camera z.
        top_center = plate.vertices[plate.vertices[:, 2] > 0.05].mean(axis=0)
        uv, z = project_points(top_center[None], K, E)
        assert depth[int(round(uv[0, 1])), int(round(uv[0, 0]))] == pytest.approx(z[0], abs=1e-3)


def test_closing_or_dropping_a_renderer_leaves_the_others_of_the_process_working():
    # pyrender's EGL platform terminated the display every renderer shares when one was
    # deleted or collected (the labelling page's closes with its thread; a time limit can
    # interrupt one being made), and the next object's render failed with EGL_BAD_DISPLAY.
    import gc
    import threading

    E = look_at_extrinsics(np.array([0, 0, 0.6]), np.zeros(3), roll=0.0)
    box = box_on_table((0.06, 0.06, 0.05))
    before, _ = _render(box, E)

    def render_and_close():
        other = DepthRenderer(64, 48)
        other.render(box, intrinsics_matrix(CameraParams(width=64, height=48))[None], E[None])
        other.close()

    worker = threading.Thread(target=render_and_close)
    worker.start()
    worker.join()
    render_and_close()  # on this thread, whose current context is then none
    dropped = DepthRenderer(32, 24)
    del dropped
    gc.collect()
    after, _ = _render(box, E)
    np.testing.assert_array_equal(after, before)


def test_sampled_cameras_stay_within_ten_degrees_of_vertical():
    intrinsics, extrinsics = sample_cameras(np.zeros(3), np.random.default_rng(0), CameraParams())
    assert intrinsics.shape == (5, 3, 3) and extrinsics.shape == (5, 4, 4)
    for E in extrinsics:
        forward = E[2, :3]  # camera z axis in world coordinates
        inclination = np.degrees(np.arccos(-forward[2]))
        assert inclination <= 10.0 + 1e-9
        assert np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(E[:3, :3]) == pytest.approx(1.0)


def test_renderer_restores_the_numpy_alias_pyrender_reads():
    renderer_for(PARAMS.width, PARAMS.height)
    # pyrender 0.1.45's Mesh.bounds reads np.infty, which numpy 2 removed.
    assert np.infty == np.inf  # noqa: NPY201
