"""The automatic reference set: stratified pools, labelled by the independent judge."""

import numpy as np
import pyarrow.parquet as pq
import trimesh

from gmd.evaluator.expert_set import POOL_STRATA, REFERENCE_ANNOTATOR, read_expert_set
from gmd.services.reference_set import build_reference
from gmd.workers.corpus import discover_corpus, reference_corpus
from gmd.workers.judge import JudgeParams
from gmd.workers.params import JobParams
from gmd.workers.reference import reference_pool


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
