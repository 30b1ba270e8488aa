"""The automatic reference set: stratified pools, labelled by the independent judge."""

import numpy as np
import pyarrow.parquet as pq
import trimesh

from gmd.evaluator.expert_set import (
    POOL_STRATA,
    REFERENCE_ANNOTATOR,
    default_reference_path,
    read_expert_set,
)
from gmd.services.reference_set import build_reference
from gmd.workers.corpus import discover_corpus, reference_corpus
from gmd.workers.judge import JudgeParams
from gmd.workers.objects import prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.reference import reference_pool
from gmd.workers.scene_draws import draw_scene_entries, scene_id
from gmd.workers.scenes import settle_scene


def test_the_pool_is_half_closure_a_third_contact_and_names_each_stratum():
    rng = np.random.default_rng(0)
    closure = (np.arange(300) < 100).astype(float)
    contact = (np.arange(300) < 200).astype(float)
    indices, strata = reference_pool(closure, contact, 60, rng)
    assert len(indices) == 60 and np.all(np.diff(indices) > 0)
    counts = {s: int(np.sum(strata == s)) for s in POOL_STRATA}
    assert counts == {"force-closure": 30, "contact": 20, "no-contact": 10}
    # Each grasp is named for the stratum it came from.
    assert np.all(closure[indices[strata == "force-closure"]] == 1)
    assert np.all(
        (contact[indices[strata == "contact"]] == 1) & (closure[indices[strata == "contact"]] == 0)
    )
    assert np.all(contact[indices[strata == "no-contact"]] == 0)
    # Too few in force closure: the others fill the pool.
    indices, strata = reference_pool((np.arange(300) < 5).astype(float), contact, 60, rng)
    assert len(indices) == 60 and int(np.sum(strata == "force-closure")) == 5


def test_the_reference_corpus_holds_at_least_forty_objects_with_the_household_ones():
    names = [entry.object_id for entry in reference_corpus()]
    assert len(names) >= 40 and len(set(names)) == len(names)
    for hard in ("objects/mug.urdf", "duck_vhacd.urdf", "teddy_vhacd.urdf", "lego/lego.urdf"):
        assert hard in names
    # The quality experiment's unseen objects (random_urdfs 100 up) stay out.
    assert not any(n.startswith("random_urdfs/1") for n in names)


def test_a_reference_set_is_labelled_by_the_judges_rate_against_its_threshold(
    tmp_path, ray_session
):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    trimesh.creation.box((0.04, 0.05, 0.06)).export(corpus / "box.stl")
    trimesh.creation.cylinder(radius=0.02, height=0.07).export(corpus / "can.stl")
    (corpus / "broken.obj").write_text("this is not a mesh\n")
    params = JobParams.of(grid_step=0.01, angles=4, evaluator="provisional")
    judge = JudgeParams(attempts=3)
    summary = build_reference(
        discover_corpus(corpus), tmp_path / "ref.parquet", params, pool_size=12, judge=judge
    )
    # The broken mesh fails alone, with its reason; the others are judged.
    assert [f["object_id"] for f in summary["failed"]] == ["broken.obj"]
    table = read_expert_set(tmp_path / "ref.parquet")
    assert table.num_rows == summary["rows"] == 24
    rates = table.column("judge_success_rate").to_numpy()
    assert np.all((rates >= 0) & (rates <= 1))
    assert np.allclose(rates * 3, np.round(rates * 3))  # a share of three attempts
    labels = table.column("label").to_numpy()
    assert np.array_equal(labels, (rates >= judge.success_threshold).astype(np.int8))
    assert 0 < labels.sum() < len(labels)  # a box is held across its faces, not everywhere
    assert set(table.column("annotator").to_pylist()) == {REFERENCE_ANNOTATOR}
    assert set(table.column("stratum").to_pylist()) <= set(POOL_STRATA)
    assert sum(summary["judge_outcomes"].values()) == 24 * 3
    assert table.column("sim_success").null_count == 0  # every metric computed for the pool
    metadata = pq.read_schema(tmp_path / "ref.parquet").metadata[b"gmd"].decode()
    assert '"success_threshold": 0.8' in metadata and "MuJoCo judge" in metadata


def test_a_scene_reference_labels_each_object_where_it_lies_among_its_neighbours(
    tmp_path, ray_session
):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    for i, size in enumerate([(0.04, 0.05, 0.06), (0.03, 0.03, 0.05), (0.05, 0.04, 0.03)]):
        trimesh.creation.box(size).export(corpus / f"box{i}.stl")
    entries = discover_corpus(corpus)
    params = JobParams.of(
        grid_step=0.01, angles=4, evaluator="provisional", scene_objects="2:2", scenes=2
    )
    judge = JudgeParams(attempts=2)
    summary = build_reference(entries, tmp_path / "ref.parquet", params, pool_size=10, judge=judge)
    assert summary["scenes"] == 2 and summary["failed"] == []
    table = read_expert_set(tmp_path / "ref.parquet")
    rows = table.to_pylist()
    assert table.num_rows == summary["rows"] == 2 * 2 * 10  # two objects a scene, 10 each
    assert sum(summary["judge_outcomes"].values()) == table.num_rows * 2
    cache = tmp_path / "prepared"
    prepared = {e.object_id: prepare_entry(e, params, cache, sandboxed=False) for e in entries}
    for index in range(2):
        drawn = draw_scene_entries(entries, index, params.spec.seed, (2, 2))
        mine = [r for r in rows if r["scene_id"] == scene_id(index)]
        # The scene a job with this spec makes, and each grasp on its object where it lies.
        assert {r["object_id"] for r in mine} == {e.object_id for e in drawn}
        scene = settle_scene(
            index,
            params.spec.seed,
            drawn,
            [prepared[e.object_id].prepared for e in drawn],
            params.gripper,
        )
        for entry, transform in zip(drawn, scene.transforms, strict=True):
            lying = prepared[entry.object_id].prepared.mesh.copy().apply_transform(transform)
            low, high = lying.bounds[0, :2] - 0.01, lying.bounds[1, :2] + 0.01
            # Grasps with contacts touch the object (those without may lie beyond it).
            touching = (r for r in mine if r["object_id"] == entry.object_id)
            for r in (r for r in touching if r["stratum"] != "no-contact"):
                assert np.all((low <= (r["x"], r["y"])) & ((r["x"], r["y"]) <= high))
    assert table.column("sim_success").null_count == 0
    assert (
        '"scene_objects": "2:2"'
        in pq.read_schema(tmp_path / "ref.parquet").metadata[b"gmd"].decode()
    )


def test_the_shipped_scene_reference_holds_the_reference_objects_in_scenes():
    table = read_expert_set(default_reference_path().with_name("reference-scenes.parquet"))
    scenes = table.column("scene_id").to_pylist()
    assert None not in scenes and len(set(scenes)) >= 10
    # Its scenes hold reference objects only (each scene draws its own, so some repeat and
    # some are left out), and most of them.
    names = {entry.object_id for entry in reference_corpus()}
    assert set(table.column("object_id").to_pylist()) <= names
    assert len(set(table.column("object_id").to_pylist())) >= 0.5 * len(names)
    rates = table.column("judge_success_rate").to_numpy()
    labels = table.column("label").to_numpy()
    assert np.array_equal(labels, (rates >= JudgeParams().success_threshold).astype(np.int8))
    assert 0 < labels.sum() < len(labels)
    assert table.column("sim_success").null_count == 0
    metadata = pq.read_schema(default_reference_path()).metadata  # the single objects' set
    assert b"scene_objects" not in metadata[b"gmd"]
