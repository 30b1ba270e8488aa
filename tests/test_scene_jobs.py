"""Scenes through the pipeline: a shard of scenes written and read back, a scene whose
object fails failing alone, and every kept positive clear of its neighbours on the way
down, checked on the geometry (the issue's first goal)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gmd.schema import open_dataset
from gmd.schema.writer import commit_shard, create_dataset
from gmd.workers.corpus import CorpusEntry
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.pipeline import process_shard
from gmd.workers.scene_draws import SceneDraw, scene_draws
from gmd.workers.scenes import in_approach, surface_samples


def _corpus(folder) -> list[CorpusEntry]:
    """Boxes and cylinders of 2.5 to 6 cm."""
    rng = np.random.default_rng(0)
    entries = []
    for i in range(6):
        a, b, c = rng.uniform(0.025, 0.06, 3)
        if i % 2 == 0:
            mesh = trimesh.creation.box(extents=(a, b, c))
        else:
            mesh = trimesh.creation.cylinder(radius=a / 2, height=b)
        path = folder / f"object_{i}.stl"
        mesh.export(path)
        entries.append(CorpusEntry(path.name, str(path)))
    return entries


@pytest.fixture(scope="module")
def scene_dataset(tmp_path_factory):
    """Three scenes of 3-4 objects and a fourth with a broken mesh, in one committed shard."""
    folder = tmp_path_factory.mktemp("scene-job")
    entries = _corpus(folder)
    broken = folder / "broken.stl"
    broken.write_text("solid nothing\nendsolid nothing\n")
    params = JobParams.of(
        scene_objects="3:4",
        scenes=3,
        grid_step=0.01,
        angles=8,
        views=2,
        image_size=160,
        target_size=0,
        evaluator="provisional",
    )
    draws = scene_draws(entries, params.spec)
    draws.append(SceneDraw(3, (entries[0], CorpusEntry("broken.stl", str(broken)))))
    root = folder / "dataset"
    create_dataset(root, job={}, gripper=params.gripper.to_dict(), evaluator={})
    cache = folder / "cache"
    summary = process_shard("shard-00000", draws, params, str(root), str(cache))
    assert commit_shard(root, "shard-00000", summary.temp_dir, summary.counts.to_dict())
    prepared = {e.object_id: prepare_entry(e, params, cache, sandboxed=False) for e in entries}
    return open_dataset(str(root)), params, draws, prepared


def test_a_shard_of_scenes_holds_their_views_masks_and_every_objects_grasps(scene_dataset):
    ds, params, draws, _ = scene_dataset
    objects = ds.objects()
    scene_ids = objects.column("scene_id").to_pylist()
    assert scene_ids == [d.object_id for d in draws for _ in d.entries]
    images = list(ds.iter_images())
    assert len(images) == 3 * params.camera.n_views  # the failed scene has none
    for image in images:
        draw = next(d for d in draws if d.object_id == image.scene_id)
        assert image.scene_objects == tuple(e.object_id for e in draw.entries)
        assert image.instance.shape == image.depth.shape
        assert image.instance.max() <= len(draw.entries)
        shown = {image.scene_objects[j - 1] for j in np.unique(image.instance) if j}
        # Grasps are kept for objects that show, and sit on the object or the table.
        named = set(image.grasps.column("object_id").to_pylist())
        assert named <= shown
        assert set(image.grasps.column("scene_id").to_pylist()) <= {image.scene_id}
        u = np.rint(image.grasps.column("u").to_numpy()).astype(int)
        v = np.rint(image.grasps.column("v").to_numpy()).astype(int)
        at = image.instance[v, u]
        own = np.array(
            [image.scene_objects.index(o) + 1 for o in image.grasps.column("object_id").to_pylist()]
        )
        assert np.all((at == own) | (at == 0))
    grasps = ds.grasps()
    assert grasps.num_rows > 0 and sum(grasps.column("label").to_pylist()) > 0


def test_a_scene_whose_object_fails_fails_alone_with_the_reason(scene_dataset):
    ds, *_ = scene_dataset
    rows = [r for r in ds.objects().to_pylist() if r["scene_id"] == "scene-000003"]
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert rows[1]["object_id"] == "broken.stl" and rows[1]["error"]
    assert rows[0]["error"].startswith("its scene failed: broken.stl: ")
    others = [r for r in ds.objects().to_pylist() if r["scene_id"] != "scene-000003"]
    assert {r["status"] for r in others} == {"ok"}


def test_no_kept_positive_touches_a_neighbour_on_the_way_down(scene_dataset):
    """Independent of PyBullet and of the clearance metric: each scene rebuilt from its
    record (the prepared meshes moved by ``scene_pose``), each neighbour's surface sampled
    densely, and no sample inside the hand's approach of any positive."""
    ds, params, _, prepared = scene_dataset
    objects = [r for r in ds.objects().to_pylist() if r["status"] == "ok"]
    grasps = ds.grasps().to_pylist()
    positives = [g for g in grasps if g["label"] == 1]
    assert positives
    checked, blocked_negatives = 0, 0
    for scene in {r["scene_id"] for r in objects}:
        rows = [r for r in objects if r["scene_id"] == scene]
        surfaces = {}
        for row in rows:
            mesh = prepared[row["object_id"]].prepared.mesh.copy()
            mesh.apply_transform(np.reshape(row["scene_pose"], (4, 4)))
            surfaces[row["object_id"]] = surface_samples(mesh)
        distinct = {
            (g["object_id"], g["x"], g["y"], g["z"], g["phi"])
            for g in positives
            if g["scene_id"] == scene
        }
        for object_id, x, y, z, phi in distinct:
            grasp = {"x": x, "y": y, "z": z, "phi": phi}
            for other, points in surfaces.items():
                if other != object_id:
                    touched = in_approach(points, grasp, params.gripper)
                    assert not touched.any(), (scene, object_id, other, grasp)
            checked += 1
        # The check can fail: the trials' negatives whose approach collided include grasps
        # with a neighbour in the way.
        for g in grasps:
            if g["scene_id"] == scene and g["label"] == 0 and g["approach_collision"] == 1:
                grasp = {k: g[k] for k in ("x", "y", "z", "phi")}
                others = [p for o, p in surfaces.items() if o != g["object_id"]]
                blocked_negatives += any(
                    in_approach(points, grasp, params.gripper).any() for points in others
                )
    assert checked > 10
    assert blocked_negatives > 0


def test_a_scene_view_exports_to_jacquard_with_every_positive_and_the_instance_mask(
    scene_dataset, tmp_path
):
    import csv

    from PIL import Image

    from gmd.schema.export import export_dataset

    ds, *_ = scene_dataset
    summary = export_dataset(ds.url, "jacquard", tmp_path / "jacquard", "native", skip_empty=False)
    images = list(ds.iter_images())
    assert summary["images"] == len(images)
    with open(tmp_path / "jacquard" / "index.csv") as handle:
        index = list(csv.DictReader(handle))
    for row, image in zip(index, images, strict=True):
        assert row["scene_id"] == image.scene_id and row["folder"].startswith(image.scene_id)
        labels = image.grasps.column("label").to_numpy()
        assert int(row["positives"]) == int(labels.sum())  # every object's positives
        lines = tmp_path / "jacquard" / row["folder"] / f"{row['file_id']}_grasps.txt"
        assert len(lines.read_text().splitlines()) == int(labels.sum())
        mask = np.asarray(Image.open(lines.with_name(f"{row['file_id']}_mask.png"))) > 0
        assert np.array_equal(mask, image.instance > 0)  # same size: no resampling


def test_the_training_loader_keeps_a_scenes_views_together(scene_dataset):
    from gmd.schema import GraspImageDataset

    ds, _, draws, _ = scene_dataset
    images = GraspImageDataset(ds)
    # The failed scene has no views; the others go by scene, not by object.
    assert images.object_ids == [d.object_id for d in draws[:3]]
    parts = images.split({"train": 0.67, "test": 0.33}, seed=0)
    assert set(parts["train"].object_ids).isdisjoint(parts["test"].object_ids)
    assert len(parts["train"]) + len(parts["test"]) == len(images) == 6


def test_a_scene_that_crashes_fails_alone_and_the_shard_goes_on(tmp_path, monkeypatch):
    """A crash inside a scene (injected into its settling: a bug or a native failure) fails
    that scene with the error and where it rose; the shard's next scene is written."""
    from gmd.workers import scene_pipeline

    entries = _corpus(tmp_path)
    params = JobParams.of(
        scene_objects="2:2", grid_step=0.02, angles=4, views=1, image_size=96,
        target_size=0, evaluator="provisional",
    )  # fmt: skip
    settle = scene_pipeline.settle_scene

    def crashing(index, *args, **kwargs):
        if index == 0:
            raise RuntimeError("the engine gave up")
        return settle(index, *args, **kwargs)

    monkeypatch.setattr(scene_pipeline, "settle_scene", crashing)
    draws = [SceneDraw(0, tuple(entries[:2])), SceneDraw(1, tuple(entries[2:4]))]
    root = tmp_path / "dataset"
    create_dataset(root, job={}, gripper=params.gripper.to_dict(), evaluator={})
    summary = process_shard("shard-00000", draws, params, str(root), str(tmp_path / "cache"))
    rows = {(o.object_id, o.status): o.error for o in summary.objects}
    crashed = [error for (object_id, status), error in rows.items() if status == "failed"]
    assert len(crashed) == 2 and all("RuntimeError: the engine gave up (at " in e for e in crashed)
    assert summary.counts.images == 1 and summary.counts.objects == 4
