"""Scenes: drawn from the seed and the index, settled together in PyBullet, recorded so
that the record rebuilds them exactly, and rendered with instance masks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from gmd.workers.corpus import CorpusEntry
from gmd.workers.objects import object_rng, prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.rendering import CameraParams, renderer_for
from gmd.workers.scene_draws import draw_scene_entries
from gmd.workers.scenes import Scene, render_scene, settle_scene

SIZES = [(0.04, 0.06, 0.05), (0.03, 0.03, 0.08), (0.05, 0.05, 0.03), (0.02, 0.07, 0.04)]


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    """Four boxes and a cylinder, prepared as a job prepares them."""
    folder = tmp_path_factory.mktemp("scene-meshes")
    meshes = [trimesh.creation.box(extents=size) for size in SIZES]
    meshes.append(trimesh.creation.cylinder(radius=0.02, height=0.06))
    params = JobParams.of(target_size=0)
    entries, prepared = [], []
    for i, mesh in enumerate(meshes):
        path = folder / f"object_{i}.stl"
        mesh.export(path)
        entries.append(CorpusEntry(path.name, str(path)))
        prepared.append(prepare_entry(entries[-1], params, folder / "cache", sandboxed=False))
    return params, entries, [p.prepared for p in prepared]


def test_a_scene_draws_its_objects_from_the_seed_and_its_index_alone():
    entries = [CorpusEntry(f"o{i}", f"/x/o{i}") for i in range(20)]
    drawn = [draw_scene_entries(entries, index, 7, (2, 5)) for index in range(30)]
    assert drawn == [draw_scene_entries(entries, index, 7, (2, 5)) for index in range(30)]
    assert all(2 <= len(d) <= 5 and len({e.object_id for e in d}) == len(d) for d in drawn)
    assert {len(d) for d in drawn} == {2, 3, 4, 5}
    assert drawn != [draw_scene_entries(entries, index, 8, (2, 5)) for index in range(30)]
    assert len(draw_scene_entries(entries[:2], 0, 7, (4, 4))) == 2  # a small corpus
    with pytest.raises(ValueError, match="MIN to MAX"):
        draw_scene_entries(entries, 0, 7, (3, 2))


def test_a_settled_scene_rests_on_the_table_and_its_record_rebuilds_it_exactly(objects):
    params, entries, prepared = objects
    scene = settle_scene(3, 11, entries, prepared, params.gripper)
    again = settle_scene(3, 11, entries, prepared, params.gripper)
    assert np.array_equal(scene.transforms, again.transforms)  # the same, bit for bit
    other = settle_scene(4, 11, entries, prepared, params.gripper)
    assert not np.allclose(scene.transforms, other.transforms)
    rebuilt = Scene.from_record(json.loads(json.dumps(scene.to_record())))
    assert np.array_equal(rebuilt.transforms, scene.transforms)
    assert rebuilt.object_ids == scene.object_ids == tuple(e.object_id for e in entries)
    assert scene.resting.all()
    meshes = scene.meshes(prepared)
    lowest = np.array([mesh.bounds[0, 2] for mesh in meshes])
    assert lowest.min() > -0.003  # nothing sank through the table
    # Dropped from one above the other, they land on the table or on each other, and
    # within reach of the centre: nothing was thrown off the table.
    centres = np.array([mesh.centroid for mesh in meshes])
    assert np.linalg.norm(centres[:, :2], axis=1).max() < 0.25
    # Nothing floats: every object touches the table or rests on another one.
    for i, mesh in enumerate(meshes):
        if lowest[i] > 0.003:
            below = [m for j, m in enumerate(meshes) if j != i]
            gaps = [trimesh.proximity.closest_point(m, mesh.vertices)[1].min() for m in below]
            assert min(gaps) < 0.004, (i, lowest[i], gaps)


def test_instance_masks_name_the_object_each_pixel_shows(objects):
    params, entries, prepared = objects
    scene = settle_scene(5, 11, entries, prepared, params.gripper)
    meshes = scene.meshes(prepared)
    camera = CameraParams(n_views=2, width=160, height=160)
    images = render_scene(meshes, object_rng(11, "views"), camera)
    assert images.instance.shape == images.depth.shape == (2, 160, 160)
    renderer = renderer_for(160, 160)
    alone = np.stack(
        [
            renderer.render(m, images.intrinsics, images.extrinsics, camera.table_size)
            for m in meshes
        ]
    )  # (objects, views, h, w): each object with only the table
    table, _ = renderer.render_scene([], images.intrinsics, images.extrinsics, camera.table_size)
    for view in range(2):
        for k in range(len(meshes)):
            shown = images.instance[view] == k + 1
            # Where the mask says k, the scene's depth is object k's own depth there. The
            # masks are a second pass: along a silhouette where two objects meet, a pixel
            # or two in a hundred may go to the other one.
            agree = np.abs(images.depth[view][shown] - alone[k, view][shown]) < 1e-3
            assert agree.mean() >= 0.97, (view, k, agree.mean())
        # Where objects are, the mask names the nearest: it is never the table.
        hit = np.where(alone[:, view] < table[view] - 1e-4, alone[:, view], np.inf)
        objects_there = np.isfinite(hit.min(axis=0))
        nearest = np.argmin(hit, axis=0) + 1
        agree = images.instance[view][objects_there] == nearest[objects_there]
        assert agree.mean() > 0.97
        # (An object's edge resting on the table is level with it: a few pixels there.)
        assert (images.instance[view][~objects_there] == 0).mean() > 0.995
    assert images.visible().any(axis=0).sum() >= 3  # most objects show in some view


def _shifted(pose: np.ndarray, offset: np.ndarray) -> np.ndarray:
    moved = pose.copy()
    moved[:2, 3] += offset
    return moved


@pytest.fixture
def flat_box(private_cache, write_box):
    """A 2.5 x 3 x 5 cm box, prepared at its size (it lies on its largest face)."""
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.preparation import PrepareParams, prepare_object

    gripper = GripperSpec()
    loaded = load_mesh(write_box(extents=(0.025, 0.03, 0.05)))
    prepared = prepare_object(loaded, gripper, PrepareParams(target_size=0.05), private_cache)
    return gripper, prepared


def test_trials_among_neighbours_fail_on_a_touched_or_dragged_neighbour(flat_box):
    """The target at the table's centre and a copy beside it, along the target's short
    side: a neighbour under the finger's path fails the approach, jaws that squeeze both
    lift the neighbour too (a failure), and with the neighbour far away the same grasp
    lifts the target alone."""
    from gmd.workers.physics import world_for

    gripper, box = flat_box
    short = int(np.argmin(box.mesh.extents[:2]))  # grasped across its short side
    side, phi = box.mesh.extents[short], np.array([0.0 if short == 0 else np.pi / 2])
    axis = np.eye(2)[short]
    body = (box.collision_path, box.mass, box.body_pose)
    centre = box.mesh.bounds.mean(axis=0)
    grasp = np.array([[centre[0], centre[1], 0.6 * box.mesh.extents[2]]])
    world = world_for(gripper)

    def trial(gap: float, at: np.ndarray = grasp) -> dict[str, list[float]]:
        neighbour = (box.collision_path, box.mass, _shifted(box.body_pose, axis * (side + gap)))
        world.load_object(*body, neighbours=(neighbour,))
        return {k: v.tolist() for k, v in world.run_trials(at, phi).items()}

    alone = trial(0.3)
    assert alone["sim_success"] == [1.0] and alone["neighbour_disturbed_aux"] == [0.0]
    # Centred under the path of the open finger: the approach comes down on it.
    under_finger = gripper.max_opening / 2 + gripper.finger_thickness / 2
    near = trial(under_finger - side)
    assert near["approach_collision"] == [1.0] and near["sim_success"] == [0.0]
    # Touching, and both inside the opening: the jaws close on the pair and lift both.
    assert 2 * side < gripper.max_opening - 2 * gripper.finger_thickness
    pair = grasp.copy()
    pair[0, :2] += axis * side / 2
    squeezed = trial(0.0, pair)
    assert squeezed["approach_collision"] == [0.0]
    assert squeezed["neighbour_disturbed_aux"] == [1.0] and squeezed["sim_success"] == [0.0]
