import json

import pytest

from gmd.evaluator.costs import default_costs_path, load_group_costs, write_group_costs
from gmd.schema.metrics import GROUP_SPECS, POSTERIORI_GROUPS, PRIORI_GROUPS
from gmd.services.cli import main


def test_the_shipped_costs_cover_every_group_and_trials_cost_more_than_geometry():
    costs = load_group_costs()
    assert set(costs) == set(GROUP_SPECS)
    assert all(cost > 0 for cost in costs.values())
    assert min(costs[g] for g in POSTERIORI_GROUPS) > 10 * max(costs[g] for g in PRIORI_GROUPS)
    assert costs["robust_trials"] > costs["trial"]
    assert default_costs_path().name == "group_costs.json"


@pytest.mark.bench
def test_bench_metrics_measures_every_group_and_writes_where_the_evaluator_reads(tmp_path, capsys):
    out = tmp_path / "costs.json"
    assert main(["bench", "metrics", "--objects", "1", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ray_backend"] == "embree"
    assert report["epsilon"]["grasps"] > 0
    costs = load_group_costs(out)
    assert costs == {g: report["groups"][g]["median"] for g in GROUP_SPECS}
    assert all(cost > 0 for cost in costs.values())
    # Ratios of thousands, which no load on the machine can turn over: a trial steps the
    # world a few hundred times where the contacts group casts two rays.
    assert costs["trial"] > 100 * costs["contacts"]
    assert costs["robust_trials"] > 100 * costs["contacts"]


def test_a_cost_file_missing_a_group_is_refused(tmp_path):
    path = tmp_path / "costs.json"
    report = {
        "groups": {g: {"median": 1.0} for g in GROUP_SPECS},
        **{k: "x" for k in ("date", "machine", "ray_backend", "command")},
        "objects": [],
    }
    write_group_costs(report, path)
    payload = json.loads(path.read_text())
    del payload["seconds_per_candidate"]["wrench"]
    path.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="lacks costs for wrench"):
        load_group_costs(path)
    with pytest.raises(FileNotFoundError, match="gmd bench metrics"):
        load_group_costs(tmp_path / "none.json")
