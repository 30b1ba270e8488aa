"""The dataset-quality experiment (`gmd bench quality`) and its parts."""

import dataclasses
import json
import math

import numpy as np
import pyarrow as pa
import pytest

torch = pytest.importorskip("torch")

from gmd.benchmarks.grasp_net import (  # noqa: E402
    crop_origin,
    grasp_loss,
    target_array,
    top_grasps,
    turn_and_mirror,
)
from gmd.benchmarks.quality import bench_quality  # noqa: E402
from gmd.benchmarks.quality_corpora import experiment_corpus  # noqa: E402
from gmd.benchmarks.quality_domains import (  # noqa: E402
    DOMAINS,
    FLOORS,
    floor_grasps,
    summarise_attempts,
)
from gmd.benchmarks.quality_labels import label_cells  # noqa: E402
from gmd.benchmarks.quality_params import NetParams, QualityParams  # noqa: E402
from gmd.benchmarks.quality_policies import POLICIES, policy_labellers  # noqa: E402
from gmd.benchmarks.quality_report import quality_goals  # noqa: E402
from gmd.benchmarks.quality_stats import sign_test, stratified_share, wilson_interval  # noqa: E402
from gmd.schema.grasps import PlanarGrasps  # noqa: E402
from gmd.schema.loader import grasp_targets  # noqa: E402
from gmd.services.cli import main  # noqa: E402
from gmd.workers.corpus import CorpusEntry  # noqa: E402
from gmd.workers.generated import REALISTIC_SHORT_SIDE  # noqa: E402
from gmd.workers.grasp_execution import GraspTester, InPlanePose  # noqa: E402
from gmd.workers.judge_attempts import OUTCOMES  # noqa: E402
from gmd.workers.meshes import load_mesh, resting_rotation  # noqa: E402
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
    found = top_grasps(maps_of(grasp), NET, jaw_px=4.0)
    assert len(found) == 1
    assert np.hypot(*(found.center[0] - grasp.center[0])) <= 1.0
    assert found.angle[0] == pytest.approx(grasp.angle[0], abs=1e-5)
    assert found.width[0] == pytest.approx(15.0, abs=1e-4)
    assert found.jaw[0] == 4.0


def test_the_best_distinct_grasps_are_apart_and_best_first():
    maps = maps_of(one_grasp(10.0, 10.0, 0.3)) * 0.6 + maps_of(one_grasp(30.0, 28.0, -0.4))
    found = top_grasps(maps, NET, jaw_px=4.0, k=4, min_distance=6.0)
    assert len(found) == 4
    # The stronger grasp first, then the weaker one, not a pixel beside the first.
    assert np.hypot(*(found.center[0] - [30.0, 28.0])) <= 1.0
    assert np.hypot(*(found.center[1] - [10.0, 10.0])) <= 1.0
    assert list(found.quality) == sorted(found.quality, reverse=True)
    gaps = [np.hypot(*(a - b)) for i, a in enumerate(found.center) for b in found.center[:i]]
    assert min(gaps) > 6.0
    # Limited to the allowed pixels, the weaker grasp comes first; an empty mask limits nothing.
    allowed = np.zeros(maps.shape[1:], bool)
    allowed[:20, :20] = True
    limited = top_grasps(maps, NET, jaw_px=4.0, k=2, allowed=allowed)
    assert np.hypot(*(limited.center[0] - [10.0, 10.0])) <= 1.0
    assert np.all(limited.center < 20)
    unlimited = top_grasps(maps, NET, jaw_px=4.0, k=1, allowed=np.zeros_like(allowed))
    assert np.hypot(*(unlimited.center[0] - [30.0, 28.0])) <= 1.0


def test_the_loss_ignores_angles_where_no_positive_painted_and_weighs_unlabelled_pixels_less():
    grasps = PlanarGrasps.from_arrays(
        [12.0, 28.0], [12.0, 28.0], [0.2, 1.0], [12.0, 12.0], [4.0, 4.0], labels=[1, 0]
    )
    target = torch.from_numpy(maps_of(grasps)[None])
    positive, labelled = target[0, 4] > 0, target[0, 5] > 0
    assert positive.any() and (labelled & ~positive).any()  # the explicit negative
    params = NetParams(width_scale=20.0, unlabelled_weight=0.1)
    exact = target[:, :4].clone()
    assert float(grasp_loss(exact, target, params)) == pytest.approx(0.0, abs=1e-7)
    # Wrong angles off the positive's rectangle cost nothing.
    wrong_angles = exact.clone()
    wrong_angles[0, 1][~positive] = 0.9
    assert float(grasp_loss(wrong_angles, target, params)) == pytest.approx(0.0, abs=1e-7)
    # The same quality error costs ten times less on an unlabelled pixel than on a negative.
    unlabelled = exact.clone()
    unlabelled[0, 0, 0, 0] = 0.5
    negative = exact.clone()
    v, u = np.argwhere((labelled & ~positive).numpy())[0]
    negative[0, 0, v, u] = 0.5
    ratio = float(grasp_loss(negative, target, params)) / float(
        grasp_loss(unlabelled, target, params)
    )
    assert ratio == pytest.approx(10.0, rel=1e-4)


def test_the_network_learns_where_a_painted_grasp_lies():
    from gmd.benchmarks.grasp_net import predict_maps, train_network

    rng = np.random.default_rng(0)
    inputs, targets = [], []
    for _ in range(16):
        u, v = rng.uniform(12, 28, 2)
        depth = np.zeros((SIZE, SIZE), np.float32)
        depth[int(v) - 4 : int(v) + 5, int(u) - 4 : int(u) + 5] = -1.0  # a block to grasp
        inputs.append(depth)
        grasps = PlanarGrasps.from_arrays(
            [u, 5.0], [v, 5.0], [0.0, 0.0], [12.0, 12.0], [4.0, 4.0], labels=[1, 0]
        )
        targets.append(maps_of(grasps))
    params = NetParams(width_scale=20.0, epochs=40, batch_size=4, learning_rate=5e-3)
    net, losses = train_network(np.stack(inputs), np.stack(targets), params)
    assert losses[-1] < 0.75 * losses[0]
    # Its best grasp on a new image is on the block.
    depth = np.zeros((SIZE, SIZE), np.float32)
    depth[16:25, 14:23] = -1.0
    found = top_grasps(predict_maps(net, depth[None])[0], params, jaw_px=4.0)
    assert 12 <= found.center[0, 0] <= 25 and 14 <= found.center[0, 1] <= 27


def test_the_crop_is_centred_on_the_object_and_stays_inside_the_image(write_box, private_cache):
    entry = CorpusEntry("box.stl", str(write_box(extents=(0.04, 0.06, 0.05))))
    tester = GraspTester(entry, JobParams.of(image_size=96))
    from gmd.schema.export import object_mask

    for offset in ((0.0, 0.0), (0.05, 0.04)):
        view = tester.view(InPlanePose(yaw=0.3, offset=offset))
        rows, cols = np.nonzero(object_mask(view.depth, view.intrinsics, view.extrinsics))
        top, left = crop_origin(view.depth, view.intrinsics, view.extrinsics, 48)
        assert 0 <= top <= 96 - 48 and 0 <= left <= 96 - 48
        if offset == (0.0, 0.0):
            assert abs(top + 24 - rows.mean()) <= 1 and abs(left + 24 - cols.mean()) <= 1
        # The crop holds the whole object.
        assert rows.min() >= top and rows.max() < top + 48
        assert cols.min() >= left and cols.max() < left + 48
    assert crop_origin(view.depth, view.intrinsics, view.extrinsics, 0) == (0, 0)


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
    names = (*POLICIES, *FLOORS)  # a network on every policy by default
    for name in (*names, "judge, realistic", "pybullet, adversarial", "judge accepts", "goal "):
        assert name in printed
    report = json.loads((out / "quality.json").read_text())
    assert (out / "quality.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "quality.png").stat().st_size > 10_000
    assert report["job"]["failed"] == []
    assert (report["job"]["train_objects"], report["job"]["test_objects"]) == (3, 3)
    # One plain job at the training point, the ranked fill-in: its labels are the hybrid ones.
    assert report["annotation"]["objects"] == 6 and report["annotation"]["positives"] > 0
    assert 0.5 < report["precision_threshold"] < 1
    for model in POLICIES:
        assert set(report["jaccard"][model]) == set(POLICIES)
        assert all(0.0 <= v <= 1.0 for v in report["jaccard"][model].values())
    runs, top_k = report["runs"], report["params"]["top_k"]
    assert [r["seed"] for r in runs] == [0, 1] and top_k == 2
    for run in runs:
        train, test = set(run["train_objects"]), set(run["test_objects"])
        # Disjoint seeds and both sizes: the test corpora are other generated corpora.
        assert {o.split("/")[0] for o in train} == {"adversarial-n2-s11", "realistic-n1-s13"}
        assert {o.split("/")[0] for o in test} == {"adversarial-n1-s12", "realistic-n2-s14"}
        assert len(run["attempts"]) == len(test) * report["params"]["poses"]
        for attempt in run["attempts"]:
            # Every model and floor tried top_k grasps on the same image, in both domains.
            for domain in DOMAINS:
                assert list(attempt[domain]) == list(names)
                assert all(len(attempt[domain][n]) == top_k for n in names)
            for n in names:
                outcomes = attempt["judge_outcome"][n]
                assert set(outcomes) <= set(OUTCOMES)
                assert attempt["judge"][n] == [int(o == "held") for o in outcomes]
        for domain in DOMAINS:
            summary = run["simulated"][domain]
            assert set(summary) == {"all", "adversarial", "realistic", "by_group"}
            for name in names:
                top = summary["all"]["top"]["rates"][name]
                precision = summary["all"]["precision"]["rates"][name]
                assert top["successes"] == sum(a[domain][name][0] for a in run["attempts"])
                assert precision["attempts"] == top_k * top["attempts"]
                assert precision["successes"] == sum(sum(a[domain][name]) for a in run["attempts"])
                by_family = [summary[f]["top"]["rates"][name] for f in ("adversarial", "realistic")]
                assert sum(r["attempts"] for r in by_family) == top["attempts"]
        # The policies label the same grasps differently (else the experiment is moot).
        assert len({run["training"][p]["positive_share"] for p in POLICIES}) >= 3
        for p in POLICIES:  # two epochs of nine crops: a run, not a lesson (see below)
            training = run["training"][p]
            assert 0 < training["loss_last_epoch"] < 10 and 0 < training["loss_first_epoch"]
    # The pooled figures are the runs' together.
    for domain in DOMAINS:
        for name in names:
            pooled = report["simulated"][domain]["all"]["precision"]["rates"][name]
            per_run = [r["simulated"][domain]["all"]["precision"]["rates"][name] for r in runs]
            assert pooled["attempts"] == sum(r["attempts"] for r in per_run)
            assert pooled["successes"] == sum(r["successes"] for r in per_run)
        assert "hybrid vs sim_success" in report["simulated"][domain]["realistic"]["top"]["paired"]
    weighted = sum(r["jaccard"]["hybrid"]["epsilon"] * r["test_images"] for r in runs)
    expected = weighted / sum(r["test_images"] for r in runs)
    assert report["jaccard"]["hybrid"]["epsilon"] == pytest.approx(expected)
    assert report["epsilon_threshold"]["threshold"] > 0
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
    assert sum(g["objects"] for g in report["difficulty"].values()) == 6
    assert (
        set(report["goals"])
        == set(report["goals_on_precision"])
        == {
            "realistic_hybrid_20_points_above_centroid",
            "realistic_hybrid_above_epsilon",
            "realistic_hybrid_above_sim_success",
            "hard_hybrid_10_points_above_centroid",
            "hybrid_jaccard_at_least_paper",
        }
    )


def test_a_test_seed_of_a_training_seed_is_refused_before_any_work(tmp_path):
    # realistic:2:1 is adversarial:2:1's shapes at other sizes.
    params = QualityParams.quick(train_corpus="adversarial:2:1", test_corpus="realistic:2:1")
    with pytest.raises(ValueError, match="must not share a seed"):
        bench_quality(params, tmp_path)
    assert not list(tmp_path.iterdir())  # nothing written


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
        "hybrid_precision": np.array([0, 1, 0, 0, 1], np.int8),
        "epsilon": np.array([0, 0, 1, 0, 1], np.int8),
        "sim_success": np.array([0, 0, 0, 1, 1], np.int8),
    }
    assert label_cells(labels).tolist() == [1, 2, 4, 8, 15]


def test_the_policies_label_the_same_rows_by_their_own_rules():
    rows = pa.table(
        {
            "object_id": ["a", "a", "a", "b"],
            "candidate_id": [4, 1, 2, 0],
            "label": [1, 1, 0, 1],
            "quality": [0.9, 0.5, None, 0.81],
        }
    )
    epsilons = {
        "a": (np.array([1, 2, 4]), np.array([0.03, 0.0, 0.01])),
        "b": (np.zeros(1, int), np.array([0.2])),
    }
    successes = {
        "a": (np.array([1, 2, 4]), np.array([0, 1, 1], np.int8)),
        "b": (np.zeros(1, int), np.array([0], np.int8)),
    }
    labellers = policy_labellers(epsilons, 0.02, successes, precision=0.8)
    assert labellers["hybrid"](rows).tolist() == [1, 1, 0, 1]
    # The precision point keeps the job's positives whose quality reaches it.
    assert labellers["hybrid_precision"](rows).tolist() == [1, 0, 0, 1]
    # The single-metric rules look each candidate up in its own object.
    assert labellers["epsilon"](rows).tolist() == [0, 1, 0, 1]
    assert labellers["sim_success"](rows).tolist() == [1, 0, 1, 0]


def _attempts(names, successes, family="realistic/blob"):
    rows = []
    for k in range(len(successes[names[0]])):
        outcome = {n: [successes[n][k]] for n in names}
        rows.append({"judge": outcome, "pybullet": outcome, "group": family})
    return rows


def test_goals_are_judged_per_size_family_and_untested_without_their_policy_or_family():
    names = ["hybrid", "hybrid_precision", *FLOORS]
    won = {"hybrid": [1] * 10, "hybrid_precision": [1] * 9 + [0], "centroid": [0] * 10}
    won["random_pixel"] = [0] * 10
    simulated = summarise_attempts(_attempts(names, won))
    realistic = simulated["judge"]["realistic"]["top"]
    assert list(realistic["rates"]) == names
    assert set(realistic["paired"]) == {
        "hybrid vs hybrid_precision",
        "hybrid vs centroid",
        "hybrid vs random_pixel",
        "hybrid_precision vs centroid",
        "hybrid_precision vs random_pixel",
    }
    goals = quality_goals(simulated, {"hybrid": {"hybrid": 0.8}})
    assert goals["realistic_hybrid_20_points_above_centroid"] is True
    assert goals["realistic_hybrid_above_epsilon"] is None
    assert goals["hard_hybrid_10_points_above_centroid"] is None  # no hard objects
    assert goals["hybrid_jaccard_at_least_paper"] is True
    # Ahead by 30 points but on three attempts: not significant, so not met.
    few = {n: v[:3] for n, v in won.items()}
    goals = quality_goals(summarise_attempts(_attempts(names, few)), {"hybrid": {"hybrid": 0.5}})
    assert goals["realistic_hybrid_20_points_above_centroid"] is False
    # The hard family needs 10 points, no test.
    hard = summarise_attempts(_attempts(names, few, family="cup"))
    assert quality_goals(hard, {})["hard_hybrid_10_points_above_centroid"] is True
    assert "adversarial" in hard["judge"] and "realistic" not in hard["judge"]


def test_trained_policies_are_checked_and_kept_in_one_order():
    assert QualityParams(trained=("sim_success", "hybrid")).trained == ("hybrid", "sim_success")
    for bad in ((), ("hybrid", "hybrid"), ("dexnet",)):
        with pytest.raises(ValueError, match="distinct names"):
            QualityParams(trained=bad)
    with pytest.raises(ValueError, match="count of grasps"):
        QualityParams(fill_in_budget=-1)
    with pytest.raises(ValueError, match="multiple of 4"):
        QualityParams(net=NetParams(crop=50))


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
    # The household meshes are copied at realistic sizes: the footprint's short side a
    # share of the opening in the realistic kind's range.
    for object_id in ids[3:]:
        entry, _ = objects[object_id]
        assert entry.path.startswith(str(tmp_path / "sized"))
        mesh = load_mesh(entry.path).mesh
        footprint = mesh.copy().apply_transform(resting_rotation(mesh)).extents[:2].min()
        low, high = REALISTIC_SHORT_SIDE
        assert 0.1 * low - 1e-6 <= footprint <= 0.1 * high + 1e-6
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
    centroid = floor_grasps(view, rng, 0.1, "centroid", k=3)
    assert all(g["u"] == pytest.approx(cols.mean()) for g in centroid)
    assert all(g["v"] == pytest.approx(rows.mean()) for g in centroid)
    assert len({g["angle"] for g in centroid}) == 3  # one centre, three axes
    picked = floor_grasps(view, rng, 0.1, "random_pixel", k=50)
    assert all(mask[int(g["v"]), int(g["u"])] for g in picked)
    # Random pixels spread over the object, not its middle.
    assert np.ptp([g["u"] for g in picked]) > 0.5 * np.ptp(cols)
    assert len({round(g["angle"], 6) for g in picked}) == 50
    with pytest.raises(ValueError, match="unknown floor"):
        floor_grasps(view, rng, 0.1, "anywhere")


@pytest.mark.bench
def test_bench_quality_scenes_quick_clears_the_same_scenes_with_both_detectors_and_the_floors(
    ray_session, private_cache, tmp_path, capsys
):
    out = tmp_path / "report"
    code = main(["bench", "quality", "--scenes", "--quick", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    for name in ("scenes vs single", "centroid", "random_pixel", "goal "):
        assert name in printed
    report = json.loads((out / "quality-scenes.json").read_text())
    # Both datasets annotated: the single objects, and the scenes (two objects each).
    single, scenes = report["annotation"]["single"], report["annotation"]["scenes"]
    assert single["object_rows"] == 3 and scenes["object_rows"] == 3 * 2
    assert single["positive_rows"] > 0 and scenes["positive_rows"] > 0
    rows = report["runs"][0]["scenes"]
    assert len(rows) == report["clearing"]["scenes"] == 2
    for row in rows:
        assert row["objects"] == 2
        for name in ("scenes", "single", "centroid", "random_pixel"):
            # One attempt per object at most, and never more cleared than attempted.
            tried = row[name]
            assert 1 <= tried["attempts"] <= 2 and tried["cleared"] <= tried["attempts"]
            assert len(tried["outcomes"]) == tried["attempts"]
            assert tried["outcomes"].count("held") == tried["cleared"]
    rates = report["clearing"]["rates"]
    assert sum(r["attempts"] for r in rates.values()) == sum(
        len(row[n]["outcomes"]) for row in rows for n in rates
    )
    assert set(report["goals"]) == {
        "scene-trained clears more objects per attempt than single-trained (p < 0.05)",
        "scene-trained beats the centroid floor by 10 points",
    }
