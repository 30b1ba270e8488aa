"""`gmd bench pipeline`: the cost of a job, stage by stage, and its projection."""

import json

import pytest

from gmd.schema.metrics import GROUP_SPECS
from gmd.services.bench.pipeline import PAPER_CORPUS, bench_pipeline
from gmd.services.cli import main
from gmd.workers.pipeline import TIMED_STAGES

pytestmark = pytest.mark.bench

COARSE = dict(grid_step=0.03, n_angles=4)


@pytest.fixture(scope="module")
def report():
    return bench_pipeline(n_objects=2, workers=1, cores=(2, 64), **COARSE)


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


def test_the_command_prints_and_writes_the_report(tmp_path, capsys):
    out = tmp_path / "pipeline.json"
    args = ["bench", "pipeline", "--objects", "1", "--workers", "1", "--cores", "8"]
    assert main([*args, "--grid-step", "0.03", "--angles", "4", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["objects"] == ["random_urdfs/000/000.urdf"]
    assert json.loads(out.read_text())["projection_paper_corpus"]["cores"].keys() == {"8"}
    assert main(["bench", "pipeline", "--cores", "8,x"]) == 2
    assert "--cores takes comma-separated integers" in capsys.readouterr().err
