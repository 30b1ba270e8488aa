"""The dataset-quality experiment (`gmd bench quality`) and its parts."""

import dataclasses
import json
import math

import numpy as np
import pyarrow as pa
import pytest

torch = pytest.importorskip("torch")

from gmd.benchmarks.grasp_net import target_array, top_grasp, turn_and_mirror  # noqa: E402
from gmd.benchmarks.quality_corpora import experiment_corpus  # noqa: E402
from gmd.benchmarks.quality_domains import (  # noqa: E402
    DOMAINS,
    FLOORS,
    floor_grasp,
    summarise_attempts,
)
from gmd.benchmarks.quality_labels import label_cells  # noqa: E402
from gmd.benchmarks.quality_params import NetParams, QualityParams  # noqa: E402
from gmd.benchmarks.quality_policies import (  # noqa: E402
    PAPER_POLICIES,
    POLICIES,
    job_positives,
    label_overlap,
    policy_labellers,
)
from gmd.benchmarks.quality_report import quality_goals  # noqa: E402
from gmd.benchmarks.quality_stats import sign_test, stratified_share, wilson_interval  # noqa: E402
from gmd.schema.grasps import PlanarGrasps  # noqa: E402
from gmd.schema.loader import grasp_targets  # noqa: E402
from gmd.services.cli import main  # noqa: E402
from gmd.workers.corpus import CorpusEntry  # noqa: E402
from gmd.workers.grasp_execution import GraspTester, InPlanePose  # noqa: E402
from gmd.workers.judge_attempts import OUTCOMES  # noqa: E402
from gmd.workers.metric_context import MetricParams  # noqa: E402
from gmd.workers.objects import grasps_metrics  # noqa: E402
from gmd.workers.params import JobParams  # noqa: E402

SIZE = 40
NET = NetParams(width_scale=20.0)


def one_grasp(u, v, angle, width=12.0, jaw=4.0) -> PlanarGrasps:
    return PlanarGrasps.from_arrays([u], [v], [angle], [width], [jaw], labels=[1])


def maps_of(grasps: PlanarGrasps) -> np.ndarray:
    return target_array(grasp_targets(grasps, (SIZE, SIZE)), NET)


def assert_same_maps(actual: np.ndarray, expected: np.ndarray):
    painted_a, painted_e = actual[0] > 0, expected[0] > 0
    # Pixels exactly on a rectangle's edge may round either way after the rotation.
    assert (painted_a != painted_e).sum() <= 2
    both = painted_a & painted_e
    assert both.sum() > 10
    np.testing.assert_allclose(actual[:, both], expected[:, both], atol=1e-5)


@pytest.mark.parametrize("turns", [1, 2, 3])
@pytest.mark.parametrize("mirror", [False, True])
def test_turned_and_mirrored_targets_are_the_targets_of_the_moved_grasp(turns, mirror):
    u, v, angle = 11.0, 23.0, math.radians(20)
    targets = torch.from_numpy(maps_of(one_grasp(u, v, angle))[None])
    depth = torch.zeros((1, 1, SIZE, SIZE))
    _, moved = turn_and_mirror(depth, targets, turns, mirror)
    # torch.rot90 over (rows, columns) once: (u, v) -> (v, W-1-u) and the axis turns -90°.
    for _ in range(turns):
        u, v, angle = v, SIZE - 1 - u, angle - math.pi / 2
    if mirror:
        u, angle = SIZE - 1 - u, -angle
    assert_same_maps(moved[0].numpy(), maps_of(one_grasp(u, v, angle)))


def test_the_top_grasp_of_a_target_map_is_the_grasp_that_painted_it():
    grasp = one_grasp(17.0, 22.0, math.radians(-35), width=15.0)
    found = top_grasp(maps_of(grasp), NET, jaw_px=4.0)
    assert np.hypot(*(found.center[0] - grasp.center[0])) <= 1.0
    assert found.angle[0] == pytest.approx(grasp.angle[0], abs=1e-5)
    assert found.width[0] == pytest.approx(15.0, abs=1e-4)
    assert found.jaw[0] == 4.0


def test_wilson_interval_and_sign_test_match_their_closed_forms():
    low, high = wilson_interval(0, 3)
    assert low == 0.0 and high == pytest.approx(0.5615, abs=1e-4)
    low, high = wilson_interval(50, 100)
    assert (low, high) == pytest.approx((0.4038, 0.5962), abs=1e-4)
    assert sign_test(0, 3) == pytest.approx(0.25)
    assert sign_test(3, 0) == pytest.approx(0.25)
    assert sign_test(9, 1) == pytest.approx(22 / 1024)
    assert sign_test(0, 0) == 1.0


def test_robust_epsilon_is_the_mean_epsilon_of_the_perturbed_grasps(write_box, private_cache):
    entry = CorpusEntry("box.stl", str(write_box(extents=(0.04, 0.06, 0.05))))
    exact = JobParams.of(
        target_size=0.06,
        metric_params=MetricParams(
            position_sigma=0.0, angle_sigma=0.0, friction_range=(1.0, 1.0), com_sigma=0.0
        ),
    )
    store = grasps_metrics(entry, exact, np.zeros((1, 3)), np.zeros(1))
    bounds = store.context.mesh.bounds
    middle = np.append(bounds.mean(axis=0)[:2], bounds[1, 2] - 0.015)
    narrow = 0.0 if np.ptp(bounds[:, 0]) < np.ptp(bounds[:, 1]) else np.pi / 2
    along = np.array([-np.sin(narrow), np.cos(narrow), 0.0])
    long_half = max(np.ptp(bounds[:, 0]), np.ptp(bounds[:, 1])) / 2
    centers = np.array([middle, middle + (long_half - 0.002) * along, middle + 0.1 * along])
    phis = np.full(3, narrow)
    # Without noise every perturbation is the grasp itself: robust ε is the nominal ε.
    store = grasps_metrics(entry, exact, centers, phis)
    store.compute("wrench")
    nominal = store.values["epsilon_quality"]
    np.testing.assert_allclose(store.metric("robust_epsilon"), nominal, rtol=1e-12)
    assert nominal[0] > 0 and nominal[2] == 0
    # With the default noise a grasp 2 mm from the end of the box often slips off it.
    noisy = grasps_metrics(
        entry, dataclasses.replace(exact, metric_params=MetricParams()), centers, phis
    )
    robust = noisy.metric("robust_epsilon")
    assert robust[0] > robust[1] > 0 and robust[2] == 0


@pytest.mark.bench
def test_bench_quality_quick_runs_end_to_end_with_all_policies_floors_and_domains(
    ray_session, private_cache, tmp_path, capsys
):
    out = tmp_path / "report"
    code = main(["bench", "quality", "--quick", "--seeds", "0,1", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    names = (*POLICIES, *FLOORS)  # --quick trains a network on every policy
    for name in (*names, "seed 0 judge", "seed 1 pybullet", "judge accepts", "goal "):
        assert name in printed
    report = json.loads((out / "quality.json").read_text())
    assert (out / "quality.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "quality.png").stat().st_size > 10_000
    assert report["job"]["failed"] == []
    assert (report["job"]["train_objects"], report["job"]["test_objects"]) == (3, 2)
    for model in POLICIES:
        assert set(report["jaccard"][model]) == set(POLICIES)
        assert all(0.0 <= v <= 1.0 for v in report["jaccard"][model].values())
    runs = report["runs"]
    assert [r["seed"] for r in runs] == [0, 1]
    for run in runs:
        train, test = set(run["train_objects"]), set(run["test_objects"])
        # Disjoint seeds: the test corpus is another generated corpus.
        assert all(o.startswith("adversarial-n3-s11/") for o in train)
        assert all(o.startswith("adversarial-n2-s12/") for o in test)
        # Every model and floor was tried on the same attempts, in both domains.
        assert len(run["attempts"]) == len(test) * report["params"]["poses"]
        for domain in DOMAINS:
            assert list(run["simulated"][domain]["rates"]) == list(names)
            for name in names:
                summary = run["simulated"][domain]["rates"][name]
                assert summary["successes"] == sum(a[domain][name] for a in run["attempts"])
        for attempt in run["attempts"]:
            assert set(attempt["judge_outcome"].values()) <= set(OUTCOMES)
            assert all(
                attempt["judge"][n] == (attempt["judge_outcome"][n] == "held") for n in names
            )
        # The paper's policies label the same grasps differently (else the experiment is moot).
        assert len({run["training"][p]["positive_share"] for p in PAPER_POLICIES}) == 3
        for p in POLICIES:
            training = run["training"][p]
            assert training["loss_last_epoch"] < training["loss_first_epoch"]
    # The pooled figures are the runs' together.
    for domain in DOMAINS:
        for name in names:
            pooled = report["simulated"][domain]["rates"][name]
            per_run = [r["simulated"][domain]["rates"][name] for r in runs]
            assert pooled["attempts"] == sum(r["attempts"] for r in per_run)
            assert pooled["successes"] == sum(r["successes"] for r in per_run)
        assert "hybrid vs sim_success" in report["simulated"][domain]["paired"]
    weighted = sum(r["jaccard"]["hybrid"]["epsilon"] * r["test_images"] for r in runs)
    expected = weighted / sum(r["test_images"] for r in runs)
    assert report["jaccard"]["hybrid"]["epsilon"] == pytest.approx(expected)
    assert report["epsilon_threshold"]["threshold"] > 0
    # The factory-default job labelled the same objects with fewer grasps filled in and
    # fewer trials; its positives are counted against the full protocol's grasp by grasp.
    full, factory = report["jobs"]["full"], report["jobs"]["factory"]
    assert full["objects"] == factory["objects"] == 5
    assert factory["filled_in"] <= min(full["filled_in"], 24 * 5)
    assert factory["filled_in"] + factory["unlabelled"] == full["filled_in"]
    assert factory["trials"] < full["trials"]
    overlap = report["hybrid_against_job"]
    assert overlap["both"] + overlap["job_only"] == factory["positives"]
    agreement = report["label_level"]["policies"]["hybrid"]["agreement"]
    assert overlap["grasps"] == agreement["grasps"]
    # The label-level comparison judged up to label_sample grasps of every non-empty cell.
    level = report["label_level"]
    cells = level["cells"].values()
    assert sum(c["judged"] for c in cells) == len(level["sampled"]) == len(level["accepted"])
    assert all(c["judged"] == min(c["grasps"], 2) for c in cells)
    assert level["attempts"] == 4 * len(level["sampled"])
    assert sum(c["accepted"] for c in cells) == sum(level["accepted"])
    for p in POLICIES:
        shares = level["policies"][p]
        assert shares["agreement"]["grasps"] == sum(c["grasps"] for c in cells)
    assert set(report["difficulty"]) <= {"blob", "handled", "cup", "lopsided", "wide"}
    assert sum(g["objects"] for g in report["difficulty"].values()) == 5
    assert set(report["goals"]) == {
        "hybrid_above_epsilon",
        "hybrid_above_sim_success",
        "trained_10_points_above_centroid",
        "hybrid_jaccard_at_least_paper",
    }


def test_a_census_of_every_cell_gives_the_population_share_exactly():
    cells = np.array([0, 0, 0, 1, 1, 3, 3, 3, 3, 7])
    values = np.array([1, 0, 0, 1, 1, 0, 0, 0, 1, 1])
    share = stratified_share(cells, np.arange(10), values, [0, 1, 3])
    assert share["estimate"] == pytest.approx(4 / 9)
    # Every grasp of the population was judged: no sampling error is left.
    assert share["interval_95"] == pytest.approx([4 / 9, 4 / 9])
    assert (share["grasps"], share["judged"]) == (9, 9)


def test_a_stratified_sample_weights_each_cell_by_its_size():
    # Cell 0 holds 90 grasps, cell 1 ten; two of each judged.
    cells = np.array([0] * 90 + [1] * 10)
    sampled = np.array([0, 1, 90, 91])
    values = np.array([0, 0, 1, 1])
    share = stratified_share(cells, sampled, values, [0, 1])
    # The unweighted sample says 50 %; the population is 90 % cell 0, whose sample is 0.
    assert share["estimate"] == pytest.approx(0.1)
    # Two judged grasps that agree do not make a cell of 90 certain.
    low, high = share["interval_95"]
    assert low == 0.0 and 0.3 < high < 1.0
    mixed = stratified_share(cells, sampled, np.array([0, 1, 1, 1]), [0, 1])
    assert mixed["estimate"] == pytest.approx(0.9 * 0.5 + 0.1)
    low, high = mixed["interval_95"]
    assert low < mixed["estimate"] < high
    assert stratified_share(cells, sampled, values, [5])["estimate"] is None


def test_label_cells_give_each_policy_its_own_bit():
    labels = {
        "hybrid": np.array([1, 0, 0, 0, 1], np.int8),
        "hybrid_job": np.array([0, 1, 0, 0, 1], np.int8),
        "epsilon": np.array([0, 0, 1, 0, 1], np.int8),
        "sim_success": np.array([0, 0, 0, 1, 1], np.int8),
    }
    assert label_cells(labels).tolist() == [1, 2, 4, 8, 15]
    assert label_overlap(labels) == {"both": 1, "full_only": 1, "job_only": 1, "grasps": 5}


class _Grasps:
    """A dataset's grasps table, all ``job_positives`` reads of a dataset."""

    def __init__(self, **columns):
        self.table = pa.table(columns)

    def grasps(self):
        return self.table


def test_the_factory_jobs_positives_label_the_same_candidates_and_nothing_else():
    full = _Grasps(
        object_id=["a", "a", "a", "b"],
        candidate_id=[0, 1, 2, 0],
        x=[0.0, 0.01, 0.02, 0.0],
        y=[0.0] * 4,
        z=[0.05] * 4,
        phi=[0.0, 0.5, 1.0, 0.0],
    )
    # The default job kept two grasps of a (one positive) and one of b (positive).
    job = _Grasps(
        object_id=["a", "a", "b"],
        candidate_id=[2, 0, 0],
        x=[0.02, 0.0, 0.0],
        y=[0.0] * 3,
        z=[0.05] * 3,
        phi=[1.0, 0.0, 0.0],
        label=[1, 0, 1],
    )
    positives = job_positives(full, job)
    assert {o: ids.tolist() for o, ids in positives.items()} == {"a": [2], "b": [0]}
    labeller = policy_labellers({}, 0.0, positives)["hybrid_job"]
    rows = full.grasps().append_column("label", pa.array([0, 0, 0, 0]))
    assert labeller(rows).tolist() == [0, 0, 1, 1]
    # A grasp of the default job that is another pose than the same candidate's.
    moved = _Grasps(**{**job.table.to_pydict(), "phi": [1.0, 0.3, 0.0]})
    with pytest.raises(RuntimeError, match="sampled other candidates"):
        job_positives(full, moved)


def _attempts(names, successes):
    rows = []
    for k in range(len(successes[names[0]])):
        outcome = {n: successes[n][k] for n in names}
        rows.append({"judge": outcome, "pybullet": outcome})
    return rows


def test_goals_about_a_policy_no_network_was_trained_on_are_not_tested():
    names = ["hybrid", "hybrid_job", *FLOORS]
    won = {"hybrid": [1] * 10, "hybrid_job": [1] * 9 + [0], "centroid": [0] * 10}
    won["random_pixel"] = [0] * 10
    simulated = summarise_attempts(_attempts(names, won))
    assert list(simulated["judge"]["rates"]) == names
    assert set(simulated["judge"]["paired"]) == {
        "hybrid vs hybrid_job",
        "hybrid vs centroid",
        "hybrid vs random_pixel",
        "hybrid_job vs centroid",
        "hybrid_job vs random_pixel",
    }
    goals = quality_goals(simulated, {"hybrid": {"hybrid": 0.8}, "hybrid_job": {}})
    assert goals["hybrid_above_epsilon"] is None and goals["hybrid_above_sim_success"] is None
    assert goals["trained_10_points_above_centroid"] is True
    assert goals["hybrid_jaccard_at_least_paper"] is True
    won["hybrid_job"] = [0] * 10
    simulated = summarise_attempts(_attempts(names, won))
    assert (
        quality_goals(simulated, {"hybrid": {"hybrid": 0.5}})["trained_10_points_above_centroid"]
        is False
    )


def test_trained_policies_are_checked_and_kept_in_one_order():
    assert QualityParams(trained=("sim_success", "hybrid")).trained == ("hybrid", "sim_success")
    for bad in ((), ("hybrid", "hybrid"), ("dexnet",)):
        with pytest.raises(ValueError, match="distinct names"):
            QualityParams(trained=bad)
    with pytest.raises(ValueError, match="count of grasps"):
        QualityParams(fill_in_budget=-1)


def test_experiment_corpora_name_generated_objects_by_their_corpus(tmp_path):
    objects = experiment_corpus("adversarial:3:5+household", tmp_path)
    ids = list(objects)
    assert ids[:3] == [
        "adversarial-n3-s5/blob-0000.obj",
        "adversarial-n3-s5/cup-0002.obj",
        "adversarial-n3-s5/handled-0001.obj",
    ]
    assert [group for _, group in objects.values()] == [
        "blob",
        "cup",
        "handled",
        *["household"] * 5,
    ]
    assert {i for i in ids[3:]} >= {"objects/mug.urdf", "jenga/jenga.urdf"}
    # A second corpus of another seed gives other names, and the same one is reused.
    again = experiment_corpus("adversarial:3:6", tmp_path)
    assert not set(again) & set(objects)
    written = (tmp_path / "adversarial-n3-s5" / "blob-0000.obj").stat().st_mtime_ns
    experiment_corpus("adversarial:3:5", tmp_path)
    assert (tmp_path / "adversarial-n3-s5" / "blob-0000.obj").stat().st_mtime_ns == written
    # A plain directory's objects are named by it, and a generated directory keeps recipes.
    by_directory = experiment_corpus(str(tmp_path / "adversarial-n3-s6"), tmp_path)
    assert list(by_directory.values())[2][1] == "handled"
    assert list(by_directory)[0] == "adversarial-n3-s6/blob-0000.obj"
    # Realistic sizes are a group of their own, recipe by recipe.
    realistic = experiment_corpus("realistic:2:7", tmp_path)
    assert [group for _, group in realistic.values()] == ["realistic/blob", "realistic/handled"]
    assert list(experiment_corpus("random_urdfs:100:2", tmp_path)) == [
        "random_urdfs/100/100.urdf",
        "random_urdfs/101/101.urdf",
    ]
    for bad, message in (
        ("adversarial:2:1+adversarial:2:1", "twice"),
        ("adversarial:x", "KIND"),
        ("adversarial:0:1", "at least one"),
        ("random_urdfs:7", "FIRST:COUNT"),
    ):
        with pytest.raises(ValueError, match=message):
            experiment_corpus(bad, tmp_path)


def test_a_world_grasp_at_a_pose_is_the_same_grasp_of_the_prepared_object():
    pose = InPlanePose(yaw=2.5, offset=(0.02, -0.01))
    point = np.array([0.013, -0.021, 0.04])
    world = (pose.matrix @ np.append(point, 1.0))[:3]
    x, y, z, phi = pose.to_object_frame(world, phi=0.3)
    np.testing.assert_allclose([x, y, z], point, atol=1e-12)
    # 0.3 - 2.5 wrapped into [-pi/2, pi/2): the axis has no direction.
    assert phi == pytest.approx(0.3 - 2.5 + np.pi)


def test_floor_grasps_land_on_the_object(write_box, private_cache):
    entry = CorpusEntry("box.stl", str(write_box(extents=(0.04, 0.06, 0.05))))
    tester = GraspTester(entry, JobParams())
    view = tester.view(InPlanePose(yaw=0.4, offset=(0.02, 0.0)))
    from gmd.schema.export import object_mask

    mask = object_mask(view.depth, view.intrinsics, view.extrinsics)
    rows, cols = np.nonzero(mask)
    rng = np.random.default_rng(3)
    centroid = floor_grasp(view, rng, 0.1, "centroid")
    assert centroid["u"] == pytest.approx(cols.mean()) and centroid["v"] == pytest.approx(
        rows.mean()
    )
    picked = [floor_grasp(view, rng, 0.1, "random_pixel") for _ in range(50)]
    assert all(mask[int(g["v"]), int(g["u"])] for g in picked)
    # Random pixels spread over the object, not its middle.
    assert np.ptp([g["u"] for g in picked]) > 0.5 * np.ptp(cols)
    assert len({round(g["angle"], 6) for g in picked}) == 50
    with pytest.raises(ValueError, match="unknown floor"):
        floor_grasp(view, rng, 0.1, "anywhere")
