import json
import os
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pytest

from gmd.evaluator.directory import default_evaluator_path
from gmd.schema import open_dataset
from gmd.schema.metrics import METRIC_GROUPS, METRIC_NAMES, in_force_closure
from gmd.services.cli import main
from gmd.services.coordinator import SHARD_PLAN
from gmd.workers.job import JobSpec

from .helpers import box_on_table

# Metrics defined for every candidate, contact or not.
ALWAYS_DEFINED = {
    "contact_found",
    "epsilon_quality",
    "wrench_volume",
    "com_offset",
    "pad_occupancy",
    "approach_clearance",
    "palm_clearance",
    "axis_alignment",
    "robust_force_closure",
    "robust_epsilon",
    "sim_success",
    "approach_collision",
    "twist_success",
    "max_shake_level",
}
# A coarse grid keeps each run to seconds; every object still has positives of both stages.
QUICK = ["--grid-step", "0.02", "--angles", "6", "--views", "2", "--image-size", "160"]


def _table_depth(record, rows, cols):
    """Depth the table (z = 0) would have at the given pixels."""
    K_inv = np.linalg.inv(record.intrinsics)
    rays = K_inv @ np.stack([cols, rows, np.ones_like(cols)]).astype(float)
    camera_to_world = np.linalg.inv(record.extrinsics)
    directions = camera_to_world[:3, :3] @ rays
    origin_z = camera_to_world[2, 3]
    return -origin_z / directions[2]  # camera-z depth, since rays have unit z


def _run(capsys, *args):
    code = main(["run", *args, "--no-progress"])
    captured = capsys.readouterr()
    return code, json.loads(captured.out) if code in (0, 1) else None, captured.err


def test_demo_run_gives_positives_negatives_images_and_a_preview(ray_session, tmp_path, capsys):
    out = tmp_path / "demo"
    # Every coarse positive filled in (no budget): each object has positives of both stages.
    job = ["--demo", "--limit", "3", "--shard-size", "2", "--out", str(out), *QUICK]
    job += ["--fill-in-budget", "0"]
    code, summary, err = _run(capsys, *job)
    assert code == 0, err
    assert summary["objects"] == 3 and summary["failed"] == 0
    assert summary["positives"] > 0 and summary["negatives"] > 0
    assert (out / "preview.png").stat().st_size > 0
    ds = open_dataset(str(out))
    # A job this small is all the shard plan's tapered end: one object a shard.
    assert ds.shard_ids == ["shard-00000", "shard-00001", "shard-00002"]
    assert ds.manifest["job"]["shard_plan"] == SHARD_PLAN
    grasps = ds.grasps()
    labels = grasps.column("label").to_numpy()
    assert labels.sum() == summary["positives"]
    # Balanced per object: as many negatives as positives, and at least the floor of 16
    # (each object has hundreds of negatives to draw from).
    objects = ds.objects()
    n_positive = objects.column("n_positive").to_numpy()
    floor = JobSpec().negatives_floor
    assert floor > 0
    assert (objects.column("n_negative").to_numpy() == np.maximum(n_positive, floor)).all()
    assert objects.column("n_unlabelled").to_pylist() == [0, 0, 0]
    filled = objects.column("n_filled_in").to_numpy()
    assert (filled >= objects.column("n_positive").to_numpy()).all() and filled.min() > 0
    # Labelled by the shipped evaluator: coarse rejections, and fine decisions where the
    # coarse stage passed a grasp, which then has the fine probabilities and all metrics.
    stages = np.asarray(grasps.column("stage").to_pylist())
    assert set(stages) == {"coarse", "fine"}
    assert set(stages[labels == 1]) == {"fine"}
    p_xgb = grasps.column("p_xgb").to_numpy(zero_copy_only=False)
    assert np.array_equal(np.isfinite(p_xgb), stages == "fine")
    manifest = json.loads((out / "manifest.json").read_text())
    thresholds = json.loads((default_evaluator_path() / "manifest.json").read_text())
    assert manifest["evaluator"]["id"] == "default"
    assert manifest["evaluator"]["content_hash"] == thresholds["content_hash"]
    assert np.all(p_xgb[labels == 1] >= thresholds["thresholds"]["xgb"] - 1e-6)
    fine = grasps.filter(pa.array(stages == "fine"))
    for name in ALWAYS_DEFINED:
        assert fine.column(name).null_count == 0, name
    # The noisy trials ran until they could not change the label: none where the rest of
    # the metrics already settled it, and then the rate over them is undefined.
    runs = fine.column("noisy_trials").to_numpy(zero_copy_only=False)
    assert fine.column("noisy_trials").null_count == 0 and ((runs >= 0) & (runs <= 5)).all()
    rate = fine.column("robust_success_rate").to_numpy(zero_copy_only=False)
    assert np.array_equal(np.isnan(rate), runs == 0)
    # Negatives come from both stages.
    assert {"coarse", "fine"} <= set(stages[labels == 0])
    on_object = []
    for record in ds.iter_images():
        assert record.depth.shape == (160, 160)
        u = record.grasps.column("u").to_numpy()
        v = record.grasps.column("v").to_numpy()
        assert np.all((u >= 0) & (u < 160) & (v >= 0) & (v < 160))
        # Rendering and projection agree: a positive grasp's centre is (nearly always) a
        # pixel that shows the object, i.e. nearer to the camera than the table there.
        positive = record.grasps.column("label").to_numpy() == 1
        centre_depth = record.grasps.column("z").to_numpy()[positive]
        rows, cols = np.round(v[positive]).astype(int), np.round(u[positive]).astype(int)
        table = _table_depth(record, rows, cols)
        on_object.extend(record.depth[rows, cols] < table - 0.5 * centre_depth)
    assert np.mean(on_object) > 0.9
    assert manifest["gripper"]["max_opening"] == 0.10

    # The same command again resumes: nothing is redone, nothing duplicated.
    code, again, _ = _run(capsys, *job)
    assert code == 0
    assert again["shards_committed"] == 0 and again["shards_already_committed"] == 3
    assert again["grasps"] == summary["grasps"] and again["positives"] == summary["positives"]
    assert open_dataset(str(out)).grasps().num_rows == grasps.num_rows


def test_provisional_labels_need_force_closure_and_a_successful_trial(
    ray_session, tmp_path, capsys
):
    out = tmp_path / "provisional"
    code, summary, _ = _run(
        capsys, "--demo", "--limit", "1", "--evaluator", "provisional", "--out", str(out), *QUICK
    )
    assert code == 0 and summary["positives"] > 0
    grasps = open_dataset(str(out)).grasps()
    assert set(grasps.column("stage").to_pylist()) == {"provisional"}
    positive = grasps.filter(grasps.column("label").to_numpy() == 1)
    closure = in_force_closure(grasps.column("antipodal_angle").to_numpy(zero_copy_only=False), 0.8)
    assert closure[grasps.column("label").to_numpy() == 1].all()
    assert set(positive.column("sim_success").to_pylist()) == {1.0}
    # Trial metrics are null exactly where no trial was run.
    no_closure = grasps.filter(~closure)
    assert no_closure.column("sim_success").null_count == no_closure.num_rows
    assert grasps.column("epsilon_quality").null_count == grasps.num_rows
    assert json.loads((out / "manifest.json").read_text())["evaluator"] == {"id": "provisional"}


def test_the_summary_is_alone_on_stdout_when_ray_reports_a_dead_worker(
    ray_session, tmp_path, capsys
):
    # Ray prints "A worker died ..." to the driver's stdout; a script parsing gmd run's
    # summary would read it first (it broke this file's JSON parsing once, in CI).
    @ray_session.remote(num_cpus=0, max_retries=0)
    def dies():
        time.sleep(1.0)
        os._exit(1)

    doomed = dies.remote()
    job = ["--demo", "--limit", "2", "--out", str(tmp_path / "out"), *QUICK]
    code, summary, err = _run(capsys, *job, "--evaluator", "provisional")
    assert code == 0 and summary["objects"] == 2  # stdout parsed as the summary alone
    assert "A worker died" in err
    with pytest.raises(ray_session.exceptions.WorkerCrashedError):
        ray_session.get(doomed)


def test_a_broken_mesh_fails_alone(ray_session, tmp_path, capsys):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    box_on_table((0.04, 0.06, 0.05)).export(corpus / "box.stl")
    (corpus / "broken.obj").write_bytes(b"\x00\xff not a mesh at all \x13" * 50)
    (corpus / "empty.ply").write_bytes(b"")
    out = tmp_path / "out"
    code, summary, err = _run(capsys, str(corpus), "--out", str(out), "--shard-size", "3", *QUICK)
    assert code == 0
    assert summary["objects"] == 3 and summary["failed"] == 2
    objects = {row["object_id"]: row for row in open_dataset(str(out)).objects().to_pylist()}
    assert objects["box.stl"]["status"] == "ok" and objects["box.stl"]["n_positive"] > 0
    assert objects["broken.obj"]["status"] == "failed" and objects["broken.obj"]["error"]
    assert objects["empty.ply"]["error"] == "mesh file is empty"
    assert "broken.obj" in err


@pytest.mark.parametrize("make_corpus", ["missing", "empty"])
def test_missing_or_empty_corpus_exits_with_one_line(tmp_path, make_corpus):
    corpus = tmp_path / "corpus"
    if make_corpus == "empty":
        corpus.mkdir()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gmd.services.cli",
            "run",
            str(corpus),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1
    assert "Traceback" not in done.stderr and "corpus" in done.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.bench
def test_bench_trials_reports_measured_rates(capsys):
    assert main(["bench", "trials", "--objects", "1", "--trials", "5"]) == 0
    report = json.loads(capsys.readouterr().out)
    (row,) = report["objects"]
    assert row["trials_timed"] == 5 and row["trials_per_s"] > 0
    assert row["candidates"] > row["in_force_closure"] > 0
    assert report["ray_backend"] == "embree"


def test_exhaustive_run_keeps_every_candidate_with_all_36_metrics(ray_session, tmp_path, capsys):
    out = tmp_path / "exhaustive"
    # Every grasp gets six trials here: a few dozen grasps are enough to see them all kept.
    coarse = ["--grid-step", "0.05", "--angles", "2", "--views", "1", "--image-size", "96"]
    code, summary, _ = _run(
        capsys, "--demo", "--limit", "1", "--exhaustive", "--out", str(out), *coarse
    )
    assert code == 0
    ds = open_dataset(str(out))
    grasps, objects = ds.grasps(), ds.objects()
    # Every distinct candidate is kept (no balancing), once per image.
    assert grasps.num_rows == objects.column("n_unique")[0].as_py()
    for name in METRIC_NAMES:
        column = grasps.column(name)
        if name in ALWAYS_DEFINED:
            assert column.null_count == 0, name
    assert ds.manifest["job"]["params"]["spec"]["exhaustive"] is True


def test_metrics_option_computes_only_the_groups_asked_for(ray_session, tmp_path, capsys):
    out = tmp_path / "priori"
    coarse = ["--grid-step", "0.03", "--angles", "4", "--views", "1", "--image-size", "96"]
    asked = ["--metrics", "shape,wrench", *coarse]
    code, _, _ = _run(
        capsys, "--demo", "--limit", "1", *asked, "--evaluator", "provisional", "--out", str(out)
    )
    assert code == 0
    grasps = open_dataset(str(out)).grasps()
    computed = {name for name in METRIC_NAMES if grasps.column(name).null_count < grasps.num_rows}
    # The groups asked for, and the nominal trial the provisional rule asks for itself.
    assert computed <= set(
        METRIC_GROUPS["contacts"]
        + METRIC_GROUPS["wrench"]
        + METRIC_GROUPS["shape"]
        + METRIC_GROUPS["trial"]
    )
    assert grasps.column("axis_alignment").null_count == 0
    # The provisional rule labels as in a plain job: the nominal trial for exactly the
    # grasps in force closure.
    antipodal = grasps.column("antipodal_angle").to_numpy(zero_copy_only=False)
    trialled = ~np.isnan(grasps.column("sim_success").to_numpy(zero_copy_only=False))
    assert np.array_equal(trialled, antipodal <= np.arctan(0.8))
    # With the evaluator the asked groups come for every grasp and the labels are the
    # lazy evaluator's: the grasps its coarse tree passes got the trials too, not all did.
    out = tmp_path / "evaluated"
    code, _, _ = _run(capsys, "--demo", "--limit", "1", *asked, "--out", str(out))
    assert code == 0
    grasps = open_dataset(str(out)).grasps()
    assert grasps.column("axis_alignment").null_count == 0
    stage = np.asarray(grasps.column("stage").to_pylist())
    assert set(stage) == {"coarse", "fine"}
    trialled = ~np.isnan(grasps.column("sim_success").to_numpy(zero_copy_only=False))
    assert trialled[stage == "fine"].all() and not trialled.all()
    code, _, err = _run(capsys, "--demo", "--metrics", "friction", "--out", str(tmp_path / "x"))
    assert code == 2 and "unknown metric group 'friction'" in err


@pytest.mark.bench
def test_the_jobs_labelling_runs_fewer_trials_than_the_full_protocol_and_says_how_it_differs():
    from gmd.benchmarks.lazy import bench_lazy

    report = bench_lazy(n_objects=1, grid_step=0.02, n_angles=6, fill_in_budget=4)
    row = report["objects"][0]
    assert row["trials_job"] <= row["trials_sequential"] < row["trials_exhaustive"]
    assert row["filled_in_job"] == min(4, row["coarse_positives"])
    # Only the coarse positives are labelled by the sequential rule: the coarse stage sees
    # the metrics exhaustive mode computes, so the rest agree exactly.
    assert row["disagreements_all"] == row["disagreements_coarse_positives"]
    assert 0.0 <= report["label_agreement_coarse_positives"] <= 1.0
    assert row["noisy_trials_per_coarse_positive"] <= 5
    assert row["coarse_recall"] is None or 0.0 <= row["coarse_recall"] <= 1.0


def test_a_shard_labels_with_the_evaluator_its_driver_handed_over(tmp_path):
    """The coordinator loads and verifies the job's evaluator once and Ray hands it to every
    shard task: the task labels with that very object and loads none by name."""
    from gmd.evaluator.model import Evaluator
    from gmd.evaluator.registry import cached_evaluator
    from gmd.schema.writer import create_dataset
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.params import JobParams
    from gmd.workers.pipeline import process_shard

    params = JobParams.of(grid_step=0.02, angles=6, views=1, image_size=64, fill_in_budget=0)
    create_dataset(tmp_path, job={}, gripper=params.gripper.to_dict(), evaluator={"id": "x"})
    entries = [demo_corpus()[0]]
    by_name = process_shard("shard-00000", entries, params, str(tmp_path))
    assert by_name.counts.positives > 0  # the shipped evaluator finds grasps here

    refusing = Evaluator.load(default_evaluator_path())
    refusing.fine_.xgb_threshold_ = refusing.fine_.svm_threshold_ = 2.0  # accepts nothing
    cached_evaluator.cache_clear()
    handed = process_shard("shard-00001", entries, params, str(tmp_path), decider=refusing)
    assert handed.counts.positives == 0
    assert cached_evaluator.cache_info().currsize == 0
