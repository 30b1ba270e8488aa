"""The clutter test's parts: a settled scene settles again when an object is taken away,
the floors see only the depth, a grasp's target is the object under it, and clearing
stops when the table is empty or the attempts run out."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gmd.benchmarks.clear_table import clear_until_empty, clutter_floor, target_under
from gmd.workers.corpus import CorpusEntry
from gmd.workers.judge import JudgeParams
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.rendering import CameraParams
from gmd.workers.scenes import render_scene, resettle


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    """A large flat box and a small cube, prepared as a job prepares them."""
    folder = tmp_path_factory.mktemp("clear-meshes")
    params = JobParams.of(target_size=0, image_size=160)
    prepared = []
    for i, size in enumerate([(0.09, 0.09, 0.03), (0.03, 0.03, 0.03)]):
        path = folder / f"box_{i}.stl"
        trimesh.creation.box(extents=size).export(path)
        entry = CorpusEntry(path.name, str(path))
        prepared.append(prepare_entry(entry, params, folder / "cache", sandboxed=False).prepared)
    return params, prepared, folder / "cache"


def _at(x: float, y: float, z: float = 0.0) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, 3] = (x, y, z)
    return transform


def test_taking_the_lower_object_away_lets_the_upper_one_down_to_the_table(boxes):
    params, prepared, _ = boxes
    # The cube rests on the flat box's top (3 cm up).
    transforms = np.stack([_at(0, 0), _at(0, 0, 0.03)])
    kept, resting = resettle(prepared, transforms, params.gripper)
    assert np.allclose(kept[1][:3, 3], [0, 0, 0.03], atol=0.003) and resting.all()
    alone, _ = resettle(prepared[1:], transforms[1:], params.gripper)
    assert abs(alone[0][2, 3]) < 0.003  # it fell the 3 cm to the table


def test_the_centroid_floor_takes_the_largest_patch_and_a_grasp_targets_the_object_under_it(
    boxes,
):
    params, prepared, _ = boxes
    transforms = [_at(-0.06, 0), _at(0.06, 0)]
    meshes = [p.mesh.copy().apply_transform(t) for p, t in zip(prepared, transforms, strict=True)]
    camera = CameraParams(n_views=1, width=160, height=160, fov_deg=30, max_inclination_deg=0)
    images = render_scene(meshes, np.random.default_rng(0), camera)
    depth, instance = images.depth[0], images.instance[0]
    k, e = images.intrinsics[0], images.extrinsics[0]
    rng = np.random.default_rng(1)
    u, v, angle, width = clutter_floor(depth, k, e, rng, params.gripper.max_opening, "centroid")
    # The mean of all object pixels would fall on the table between the boxes.
    assert instance[round(v), round(u)] == 1
    assert target_under(instance, u, v, angle, width, 8.0) == 0
    for _ in range(20):
        u, v, _, _ = clutter_floor(depth, k, e, rng, params.gripper.max_opening, "random_pixel")
        # On an object, or at its rim (the depth's mask and the instance pass may differ
        # by a pixel at an edge).
        around = instance[round(v) - 1 : round(v) + 2, round(u) - 1 : round(u) + 2]
        assert around.max() in (1, 2)
    assert target_under(instance, 2.0, 2.0, 0.0, 3.0, 3.0) is None  # a corner of table
    with pytest.raises(ValueError, match="unknown floor"):
        clutter_floor(depth, k, e, rng, 0.1, "middle")


def test_clearing_takes_a_held_object_away_and_stops_at_the_limit_or_an_empty_table(boxes):
    params, prepared, cache = boxes
    judge = JudgeParams(attempts=1)
    transforms = np.stack([_at(-0.06, 0), _at(0.06, 0)])

    def on_the_cube(depth, intrinsics, extrinsics, rng):
        # The cube's centre in the image, closing along x: a grasp the judge holds.
        centre = np.array([0.06, 0.0, 0.015, 1.0])
        u, v, w = intrinsics @ (extrinsics @ centre)[:3]
        axis = np.array([0.07, 0.0, 0.015, 1.0])
        ua, va, wa = intrinsics @ (extrinsics @ axis)[:3]
        angle = float(np.arctan2(va / wa - v / w, ua / wa - u / w))
        return u / w, v / w, angle, 40.0

    def on_the_table(depth, intrinsics, extrinsics, rng):
        return 1.0, 1.0, 0.0, 4.0

    rng = np.random.default_rng(0)
    cube_first = clear_until_empty(
        on_the_cube, prepared, transforms, params, judge, cache, rng, per_object=2
    )
    # The cube is held and taken away; then the grasp lands on the table: empty, until the
    # limit of two attempts per object.
    assert cube_first["outcomes"][0] == "held"
    assert cube_first["cleared"] == 1 and cube_first["attempts"] == 4
    assert cube_first["outcomes"][1:] == ["empty"] * 3
    missed = clear_until_empty(
        on_the_table, prepared, transforms, params, judge, cache, rng, per_object=1
    )
    assert missed == {"attempts": 2, "cleared": 0, "outcomes": ["empty", "empty"]}
    alone = clear_until_empty(
        on_the_cube, prepared[1:], transforms[1:], params, judge, cache, rng, per_object=3
    )
    assert alone == {"attempts": 1, "cleared": 1, "outcomes": ["held"]}  # the table is empty
