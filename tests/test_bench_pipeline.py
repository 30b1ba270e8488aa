"""`gmd bench pipeline`: the cost of a job, stage by stage, and its projection."""

import dataclasses
import json
import tempfile
from pathlib import Path

import pybullet_data
import pytest

from gmd.benchmarks.pipeline import PAPER_CORPUS, bench_pipeline
from gmd.schema.metrics import GROUP_SPECS
from gmd.services.cli import main
from gmd.workers.corpus import discover_corpus
from gmd.workers.pipeline import TIMED_STAGES

pytestmark = pytest.mark.bench

COARSE = dict(grid_step=0.03, n_angles=4)


@pytest.fixture(scope="module")
def report():
    return bench_pipeline(n_objects=2, workers=1, cores=(2, 64), baseline=1, **COARSE)


def test_the_stages_account_for_the_workers_time(report):
    assert sum(report["stage_share"].values()) == pytest.approx(1.0)
    # What no stage claims (loop overhead between stages) is a sliver; a share of the same
    # wall time, so a slower or busier machine scales both sides alike.
    assert report["stage_share"]["other"] < 0.05
    for row in report["per_object"]:
        seconds = row["stage_seconds"]
        assert set(TIMED_STAGES) | {"contacts", "write"} <= set(seconds)
        assert set(seconds) <= set(TIMED_STAGES) | set(GROUP_SPECS) | {"write"}
        assert min(seconds.values()) >= -1e-3
        assert sum(seconds.values()) <= row["wall_seconds"] + 1e-6
        # Loading and preparing runs in the sandbox's child: its CPU counts too.
        assert row["sandbox_cpu_seconds"] > 0
        assert row["cpu_seconds"] >= row["sandbox_cpu_seconds"]
        assert row["trials"] > 0 and row["peak_rss_mb"] > 100


def test_lazy_is_compared_with_exhaustive_and_the_corpus_is_projected(report):
    exhaustive = report["exhaustive"]
    assert not exhaustive["measured"]
    for row in exhaustive["objects"]:
        assert row["exhaustive_trials"] > row["lazy_trials"]
        assert row["exhaustive_cpu_seconds_estimated"] > row["lazy_cpu_seconds"]
    mean = report["cpu_seconds_per_object"]["mean"]
    for cores, figures in report["projection_paper_corpus"]["cores"].items():
        assert figures["hours"] == pytest.approx(PAPER_CORPUS * mean / int(cores) / 3600)
    assert report["density"] == {"grid_step": 0.03, "n_angles": 4}


def test_the_full_protocol_runs_side_by_side_on_the_first_objects(report):
    full = report["full_protocol"]
    assert full["objects"] == report["objects"][:1]
    job, old = report["per_object"][0], full["per_object"][0]
    # The same object and grasps: the budget and the sequential rule only ever skip trials.
    assert old["grasps"] == job["grasps"] and old["trials"] >= job["trials"]
    assert full["trial_ratio_median"] == pytest.approx(old["trials"] / max(job["trials"], 1))
    assert report["fill_in_budget"] == 24 and report["sequential_trials"]
    assert report["goal_met"] is False  # two objects are too few to claim the goal


def test_a_corpus_runs_as_one_job_through_a_coordinator(tmp_path):
    from gmd.benchmarks.corpus_run import bench_corpus
    from gmd.workers.params import JobParams

    params = JobParams.of(grid_step=0.03, angles=4, views=1, image_size=64)
    report = bench_corpus(count=2, workers=1, out=str(tmp_path / "ds"), params=params)
    assert report["job"]["state"] == "succeeded" and report["objects"] == 2
    assert report["failed"] == len(report["failed_objects"]) == 0
    assert report["dataset_bytes"] > 0 and report["objects_per_minute"] > 0
    assert report["peak_rss_mb_per_worker"] and min(report["peak_rss_mb_per_worker"]) > 50
    per_core = report["objects_per_minute"] / 1
    assert report["projection"]["hours"] == pytest.approx(PAPER_CORPUS / (per_core * 64) / 60)


def test_the_command_prints_and_writes_the_report(tmp_path, capsys):
    out = tmp_path / "pipeline.json"
    args = ["bench", "pipeline", "--objects", "1", "--workers", "1", "--cores", "8"]
    assert main([*args, "--grid-step", "0.03", "--angles", "4", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["objects"] == ["random_urdfs/000/000.urdf"]
    assert json.loads(out.read_text())["projection_paper_corpus"]["cores"].keys() == {"8"}
    assert main(["bench", "pipeline", "--cores", "8,x"]) == 2
    assert "--cores takes comma-separated integers" in capsys.readouterr().err


def test_the_service_benchmark_runs_both_modes_and_worker_counts_and_judges_its_goals():
    from gmd.benchmarks.service import bench_service

    before = set(Path(tempfile.gettempdir()).glob("gmd-bench-service-*"))
    report = bench_service(n_objects=2, grid_step=0.03, n_angles=4, seconds=1.0, ceiling_rounds=1)
    # Its datasets were only measured: the benchmark removes its work folder.
    assert set(Path(tempfile.gettempdir()).glob("gmd-bench-service-*")) <= before
    throughput = report["throughput"]
    assert set(throughput) == {"service_first_job", "service_next_job", "one_shot"}
    for name, runs in throughput.items():
        for run in runs.values():
            assert run["object_seconds"] > 0 and -0.01 < run["overhead_share"] < 1
            # The parts of the time outside objects add up to it.
            parts = run["outside_objects"]
            assert sum(parts.values()) == pytest.approx(run["overhead_share"])
            assert parts["shard_writing"] > 0
        assert report["speedup_2_over_1"][name] == pytest.approx(
            runs["2"]["objects_per_minute"] / runs["1"]["objects_per_minute"]
        )
    for workers in ("1", "2"):
        one_shot = throughput["one_shot"][workers]["outside_objects"]
        first = throughput["service_first_job"][workers]["outside_objects"]
        after = throughput["service_next_job"][workers]["outside_objects"]
        # gmd run starts a Ray of its own; the coordinator joins the running cluster for its
        # first job and is still joined for the next. Only the service's record of a job
        # (claimed, evaluator checked, dataset created) is counted before the job's clock.
        assert one_shot["ray_start"] > first["ray_start"] > 0 and after["ray_start"] == 0
        assert one_shot["job_setup"] == 0 and first["job_setup"] > 0 and after["job_setup"] > 0
    ceiling = report["machine_ceiling"]
    # Measured before the jobs and after them; one round: one process alone, then two.
    assert [(len(m["alone"]), len(m["two"])) for m in ceiling["measurements"]] == [(1, 2)] * 2
    runs = [run for m in ceiling["measurements"] for run in m["alone"] + m["two"]]
    assert all(run["failed_objects"] == 0 and run["cpu_seconds"] > 0 for run in runs)
    assert ceiling["speedup"] == pytest.approx(
        2 * ceiling["alone_seconds"] / ceiling["side_by_side_seconds"]
    )
    for name, speedup in report["speedup_2_over_1"].items():
        assert report["speedup_of_ceiling"][name] == pytest.approx(speedup / ceiling["speedup"])
    assert report["goals"]["met"] is False  # two objects: too few to claim anything
    assert report["goals"]["against_ceiling"]["met"] is False
    assert set(report["goals"]["met_by"]) == set(throughput)
    assert set(report["goals"]["against_ceiling"]["met_by"]) == set(throughput)
    assert report["api_latency"]["requests"] == 100


def test_the_warmed_cache_is_the_one_a_job_reads(tmp_path, monkeypatch):
    from gmd.benchmarks.service import warm_cache
    from gmd.workers.params import JobParams
    from gmd.workers.pipeline import process_object

    entries = discover_corpus(Path(pybullet_data.getDataPath()) / "random_urdfs")[:1]
    warm_cache(entries, tmp_path)
    warmed = sorted((tmp_path / "prepared").iterdir())
    assert len(warmed) == 1 and (warmed[0] / "prepared.json").exists()
    # A job's worker finds its cache through $GMD_CACHE_DIR: a hit adds no entry.
    monkeypatch.setenv("GMD_CACHE_DIR", str(tmp_path))
    params = JobParams.of(grid_step=0.03, angles=4, views=1, image_size=64)
    assert process_object(entries[0], params).record.status == "ok"
    assert sorted((tmp_path / "prepared").iterdir()) == warmed


def test_a_process_of_the_machine_ceiling_that_dies_is_reported_at_once(tmp_path):
    from gmd.benchmarks.service import machine_ceiling
    from gmd.workers.params import JobParams

    entries = discover_corpus(Path(pybullet_data.getDataPath()) / "random_urdfs")[:1]
    # The evaluator cannot be loaded: each process dies before the barrier, and the other
    # of a pair would wait there for ever.
    params = JobParams.of(evaluator=str(tmp_path / "no-evaluator"))
    with pytest.raises(RuntimeError, match="a process of the machine's ceiling exited with"):
        machine_ceiling(entries, params, tmp_path, rounds=1)


def test_the_goal_against_the_machine_ceiling_needs_both_parts_and_enough_objects():
    from gmd.benchmarks.service import CEILING_SHARE_GOAL, judged

    def met(of_ceiling, overhead, objects=60):
        throughput = {"service_next_job": {"2": {"overhead_share": overhead}}}
        shares = {"service_next_job": of_ceiling}
        return judged(shares, CEILING_SHARE_GOAL, throughput, objects)["met"]

    assert met(0.95, 0.04)
    assert met(0.90, 0.0499)  # at the bound of 1.8x of an ideal 2x
    assert not met(0.89, 0.04)  # too little of what the machine allows
    assert not met(0.99, 0.05)  # the overhead as written: under 5 %
    assert not met(0.99, 0.01, objects=19)


def test_the_machine_ceiling_pools_its_measurements_by_their_medians():
    from gmd.benchmarks.service import pooled_ceiling

    def runs(*seconds):
        return [{"wall_seconds": s, "cpu_seconds": s * 0.9, "failed_objects": 0} for s in seconds]

    before = {"objects": 4, "rounds": 1, "alone": runs(10.0), "two": runs(12.0, 14.0)}
    after = {"objects": 4, "rounds": 1, "alone": runs(11.0), "two": runs(13.0, 16.0)}
    ceiling = pooled_ceiling([before, after])
    # Medians: alone 10.5 s, a process of the two 13.5 s; two do twice the work meanwhile.
    assert ceiling["speedup"] == pytest.approx(2 * 10.5 / 13.5)
    assert ceiling["cpu_growth"] == pytest.approx(13.5 / 10.5 - 1)
    assert ceiling["measurements"] == [before, after]


def test_repeated_worker_counts_alternate_and_pool_by_worker_time():
    from gmd.benchmarks.service import pooled, worker_order

    assert worker_order(1) == [1, 2]
    assert worker_order(2) == [1, 2, 2, 1]  # a steady drift falls on both counts alike
    assert worker_order(3) == [1, 2, 2, 1, 1, 2]

    def run(span, workers, object_seconds, writing):
        worker_seconds = workers * span
        overhead = 1 - object_seconds / worker_seconds
        return {
            "objects": 10,
            "job_seconds": span,
            "objects_per_minute": 10 / span * 60,
            "worker_seconds": worker_seconds,
            "object_seconds": object_seconds,
            "overhead_share": overhead,
            "outside_objects": {"shard_writing": writing, "between_tasks": overhead - writing},
        }

    short, long = run(50, 2, 95, 0.02), run(150, 2, 270, 0.06)
    assert pooled([short]) is short
    both = pooled([short, long])
    # 20 objects in 200 s; the long run's 300 worker-seconds weigh three times the short's.
    assert both["objects_per_minute"] == pytest.approx(6.0)
    assert both["overhead_share"] == pytest.approx(1 - 365 / 400)
    assert both["outside_objects"]["shard_writing"] == pytest.approx((0.02 + 3 * 0.06) / 4)
    assert sum(both["outside_objects"].values()) == pytest.approx(both["overhead_share"])
    assert both["runs"] == [short, long] and both["job_seconds"] == 100


def test_the_fill_in_benchmark_runs_its_configurations_on_the_same_objects_and_judges():
    from gmd.benchmarks.fill_in import bench_fill_in, parse_config

    report = bench_fill_in(
        first=100,
        count=2,
        budget=8,
        strategies=("even:votes", "ranked:training:6"),
        workers=1,
        grid_step=0.02,
        angles=6,
        judge_sample=2,
        judge_probe=2,
    )
    assert report["objects"] == ["random_urdfs/100/100.urdf", "random_urdfs/101/101.urdf"]
    # The probe judges two coarse positives of each object, whatever a configuration keeps.
    probe = report["probe"]
    assert probe["objects_probed"] == 2 and probe["errors"] == {}
    found = probe["objects_where_the_judge_finds_a_positive"]
    assert 0 <= found <= 2
    for name, budget in (("even:votes", 8), ("ranked:training:6", 6)):
        measured = report["strategies"][name]
        assert measured["objects_ok"] == 2 and measured["failed"] == []
        # Each configuration spends at most its budget, and counts what it kept per object.
        assert 0 < measured["filled_in_per_object_mean"] <= budget
        assert sum(measured["per_object"].values()) == measured["positives_per_object"]["total"]
        judge = measured["judge"]
        # Up to two of each kind judged per object; every kept object has 16 negatives.
        assert judge["judged_negatives"] == 4
        assert judge["judged_positives"] == sum(min(2, n) for n in measured["per_object"].values())
        assert judge["confirmed_positives_estimate"] <= measured["positives_per_object"]["total"]
        # The density goals count only the objects where the judge accepted something.
        assert measured.get("where_the_judge_finds_a_positive", {"objects": 0})["objects"] == found
    assert "positives_ranked:training:6_over_even:votes" in report
    assert parse_config("ranked", "precision", 30) == {
        "fill_in": "ranked",
        "operating_point": "precision",
        "fill_in_budget": 30,
    }
    for wrong in ("spread", "ranked:recall", "ranked:votes:many", "ranked:votes:0"):
        with pytest.raises(ValueError, match="configuration"):
            parse_config(wrong, "votes", 24)


def test_an_object_the_fill_in_benchmark_cannot_prepare_fails_alone(tmp_path):
    from gmd.benchmarks.fill_in import _configs_task
    from gmd.workers.corpus import CorpusEntry
    from gmd.workers.params import JobParams

    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    jobs = {name: JobParams.of(fill_in=name).to_dict() for name in ("even", "ranked")}
    rows = _configs_task(CorpusEntry("broken", str(broken)), jobs, str(tmp_path / "c"), 2, 0)
    assert set(rows) == {"even", "ranked"}
    assert all(r["status"] == "failed" and r["error"] for r in rows.values())


def test_the_scenes_benchmark_labels_the_same_objects_alone_and_in_scenes_and_judges(tmp_path):
    from gmd.benchmarks.scenes import ScenesParams, bench_scenes

    params = dataclasses.replace(ScenesParams.quick(), without_neighbours=True)
    report = bench_scenes(params, tmp_path, 1, str(tmp_path / "cache"))
    single, scenes = report["single"], report["scenes"]
    assert report["objects"] == single["rows"] == 6 and single["failed"] == 0
    # Two scenes of two or three of the six objects, each a row of its own.
    assert 4 <= scenes["rows"] <= 6 and scenes["failed"] == 0
    for kind in (single, scenes):
        assert 0 < kind["labelled_objects"] <= kind["rows"]
        assert kind["cpu_per_labelled_object"] > 0
        assert 0 <= kind["judged"] <= params.judged * kind["rows"]
        # No kept positive's approach meets a neighbour; alone there is none to meet.
        assert kind["approach_meets_neighbour"] == 0
    assert single["judged"] > 0 and 0 <= single["judge_accepts"] <= 1
    assert report["cpu_ratio"] == pytest.approx(
        scenes["cpu_per_labelled_object"] / single["cpu_per_labelled_object"]
    )
    assert len(report["goals"]) == 3
    # Each judged scene positive is judged again with its neighbours taken away.
    assert ("judge_accepts_without_neighbours" in scenes) == (scenes["judged"] > 0)
    assert "judge_accepts_without_neighbours" not in single
    if scenes["judged"]:
        assert 0 <= scenes["judge_success_rate_mean_without_neighbours"] <= 1
    # Alone, an object the judge is given rests where it was put.
    shift = single["judge_settle_shift_mm"]
    assert shift["objects"] > 0 and shift["median"] < 2.0
