"""The two-stage evaluator: training, its directory on disk, and expert-set files."""

import json
import pickle
from collections import Counter

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.utils.estimator_checks import parametrize_with_checks

from gmd.evaluator.costs import load_group_costs
from gmd.evaluator.decision import ChosenFillIn, MatrixSource
from gmd.evaluator.expert_set import (
    ExpertSetError,
    expert_metrics,
    expert_table,
    read_expert_set,
    retired_rule_labels,
    write_expert_set,
)
from gmd.evaluator.fine import FineModel
from gmd.evaluator.model import Evaluator, EvaluatorError
from gmd.evaluator.training import compare_evaluators, train_evaluator
from gmd.schema.metrics import GROUP_SPECS, METRIC_NAMES


def synthetic_expert_set(n_objects=6, per_object=80, seed=0):
    """Metric vectors where good grasps are in force closure, succeed and are central."""
    rng = np.random.default_rng(seed)
    n = n_objects * per_object
    metrics = {name: rng.normal(size=n) for name in METRIC_NAMES}
    closure = rng.random(n) < 0.5
    success = closure & (rng.random(n) < 0.7)
    # In force closure exactly where antipodal_angle <= atan(0.8) (issue 16 dropped the
    # force_closure column, a function of this one); two values, as that column had.
    metrics["antipodal_angle"] = np.where(closure, 0.2, 1.2)
    metrics["sim_success"] = success.astype(float)
    metrics["epsilon_quality"] = np.where(closure, rng.gamma(2.0, 0.02, n), 0.0)
    metrics["center_distance"] = rng.random(n)
    label = success & (metrics["center_distance"] < 0.6)
    metrics["grasp_width"][~closure] = np.nan  # undefined where there is no contact
    return expert_table(
        {
            "object_id": [f"object-{i // per_object}" for i in range(n)],
            "x": rng.normal(0, 0.01, n),
            "y": rng.normal(0, 0.01, n),
            "z": np.full(n, 0.02),
            "phi": rng.uniform(-np.pi / 2, np.pi / 2, n),
            "label": label.astype(np.int8),
            "annotator": ["test"] * n,
            "origin": ["import"] * n,
            **metrics,
        }
    )


@pytest.fixture(scope="module")
def trained():
    table = synthetic_expert_set()
    return table, train_evaluator(table, load_group_costs(), seed=0)


def test_training_reaches_the_recall_target_and_the_fine_stage_is_precise(trained):
    table, evaluator = trained
    report = evaluator.report_
    assert report["pruning_recall"] >= 0.99
    assert report["training_scores"]["coarse"]["recall"] >= 0.95
    assert report["training_scores"]["fine"]["precision"] >= 0.9
    decided = evaluator.decide(expert_metrics(table))
    assert set(decided.stage) <= {"coarse", "fine"}
    # The fine probabilities exist exactly where the coarse stage passed the grasp.
    assert np.array_equal(np.isfinite(decided.p_xgb), decided.stage == "fine")
    assert np.array_equal(decided.rejected_by != "", decided.label == 0)


class CountingSource:
    """A metric source over known vectors that records which groups it was asked for."""

    def __init__(self, X):
        self.inner = MatrixSource(X)
        self.asked = Counter()

    def __len__(self):
        return len(self.inner)

    def group_values(self, group, indices):
        self.asked[group] += len(indices)
        return self.inner.group_values(group, indices)

    def complete(self, indices):
        for group in GROUP_SPECS:
            self.asked[group] += len(indices)
        return self.inner.complete(indices)


def test_the_lazy_decision_equals_the_full_one_and_asks_only_what_it_needs(trained):
    table, evaluator = trained
    X = expert_metrics(table)
    source = CountingSource(X)
    lazy, full = evaluator.decide(source), evaluator.decide(X)
    assert np.array_equal(lazy.label, full.label)
    assert np.array_equal(lazy.stage, full.stage)
    np.testing.assert_array_equal(lazy.p_xgb, full.p_xgb)
    passed = int((full.stage == "fine").sum())
    # Every group is asked for the fill-in of what passed; the tree's root group for all.
    assert all(lazy.requested[g] >= passed for g in GROUP_SPECS)
    assert max(lazy.requested.values()) == len(X)
    assert sum(lazy.requested.values()) < len(X) * len(GROUP_SPECS)
    assert sum(source.asked.values()) < len(X) * len(GROUP_SPECS)


def test_a_fill_in_budget_labels_only_the_chosen_coarse_positives_and_keeps_no_other(trained):
    from gmd.workers.balance import balance

    table, evaluator = trained
    X = expert_metrics(table)
    full = evaluator.decide(X)
    passed = np.flatnonzero(full.stage == "fine")
    chosen = passed[::3]
    source = CountingSource(X)
    budgeted = evaluator.decide(source, fill_in=ChosenFillIn(chosen))
    assert np.array_equal(np.flatnonzero(budgeted.stage == "fine"), chosen)
    left_out = np.setdiff1d(passed, chosen)
    assert set(budgeted.stage[left_out]) == {"unlabelled"}
    # The chosen grasps get the labels they get without a budget; the rest no verdict.
    assert np.array_equal(budgeted.label[chosen], full.label[chosen])
    assert np.isnan(budgeted.p_xgb[left_out]).all() and (budgeted.rejected_by[left_out] == "").all()
    # The fill-in computed every group for the chosen ones only.
    assert source.asked["robust_trials"] == len(chosen)
    keep = balance(budgeted.label, budgeted.rejected_by, np.random.default_rng(0))
    assert not np.isin(left_out, keep).any() and budgeted.label.sum() > 0
    with pytest.raises(ValueError, match="coarse tree passed"):
        evaluator.decide(X, fill_in=ChosenFillIn(np.arange(len(X))))


def test_the_evaluator_and_the_fine_model_follow_scikit_learn(trained):
    table, evaluator = trained
    X, y = expert_metrics(table), table.column("label").to_numpy()
    assert clone(evaluator).get_params() == evaluator.get_params()
    assert not hasattr(clone(evaluator), "tree_")
    objects = table.column("object_id").to_pylist()
    fresh = Evaluator(load_group_costs())
    assert fresh.fit(X, y, groups=objects) is fresh
    np.testing.assert_array_equal(evaluator.predict(X), evaluator.decide(X).label)
    proba = evaluator.predict_proba(X)
    assert proba.shape == (len(X), 2) and np.allclose(proba.sum(axis=1), 1)
    np.testing.assert_array_equal(proba[:, 1] >= 0.5, evaluator.predict(X) == 1)
    fine = FineModel(target_precision=0.9, seed=1)
    assert fine.fit(X, y) is fine and fine.get_params() == {"target_precision": 0.9, "seed": 1}
    p_xgb, p_svm = fine.model_probabilities(X)
    np.testing.assert_array_equal(fine.predict(X), fine.accept(p_xgb, p_svm))


def _fine_model_exceptions(estimator):
    return {
        "check_fit2d_1feature": "ten samples cannot be cross-validated for thresholds: the "
        "model says it needs four grasps of each label, not a number of features"
    }


@parametrize_with_checks(
    [FineModel(target_precision=0.8)], expected_failed_checks=_fine_model_exceptions
)
def test_the_fine_model_passes_scikit_learns_estimator_checks(estimator, check):
    check(estimator)


def test_the_fine_model_says_how_many_grasps_it_needs():
    X = np.random.default_rng(0).normal(size=(12, len(METRIC_NAMES)))
    with pytest.raises(ValueError, match="at least 4 grasps of each label"):
        FineModel().fit(X, np.r_[np.zeros(9), np.ones(3)])


def test_save_load_predict_round_trip_is_bit_identical(trained, tmp_path):
    table, evaluator = trained
    X = expert_metrics(table)
    before = evaluator.decide(X)
    evaluator.save(tmp_path / "ev")
    loaded = Evaluator.load(tmp_path / "ev")
    after = loaded.decide(X)
    for key in ("label", "stage"):
        assert np.array_equal(getattr(before, key), getattr(after, key)), key
    for key in ("p_xgb", "p_svm"):
        np.testing.assert_array_equal(getattr(before, key), getattr(after, key))
    assert loaded.content_hash_ == evaluator.content_hash_
    assert sorted(p.name for p in (tmp_path / "ev").iterdir()) == [
        "coarse_tree.npz",
        "fine_svm.skops",
        "fine_xgb.json",
        "manifest.json",
    ]


class _Payload:
    """Unpickling this object writes a file: the proof that a pickle was loaded."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_pickle_in_an_evaluator_directory_is_refused_and_never_run(trained, tmp_path):
    _, evaluator = trained
    directory = evaluator.save(tmp_path / "ev")
    marker = tmp_path / "pickle-ran"
    (directory / "extra_model.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(EvaluatorError, match="does not list.*extra_model.pkl"):
        Evaluator.load(directory)
    assert not marker.exists()
    # A pickle smuggled in under a listed name fails its hash instead.
    (directory / "extra_model.pkl").unlink()
    (directory / "fine_svm.skops").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(EvaluatorError, match="does not match its manifest hash"):
        Evaluator.load(directory)
    assert not marker.exists()


def test_a_tampered_manifest_is_refused(trained, tmp_path):
    _, evaluator = trained
    directory = evaluator.save(tmp_path / "ev")
    manifest = directory / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"xgb": ', '"xgb": 0.0001 + ', 1))
    with pytest.raises(EvaluatorError):
        Evaluator.load(directory)
    with pytest.raises(EvaluatorError, match="not an evaluator directory"):
        Evaluator.load(tmp_path)


COMPARED = {
    "coarse",
    "fine",
    "fine_at_precision",
    "fine_at_training",
    "epsilon_only",
    "sim_success_only",
    "retired_metric_rule",
}


def test_the_comparison_reports_all_four_evaluators_and_the_retired_rule():
    report = compare_evaluators(synthetic_expert_set(seed=1), load_group_costs(), seed=0)
    rows = report["evaluators"]
    assert set(rows) == COMPARED
    assert not set(report["test_objects"]) & set(report["train_objects"])
    # Good grasps need more than success here, so the fine model beats success alone.
    assert rows["fine"]["accuracy"] > rows["sim_success_only"]["accuracy"]
    assert rows["coarse"]["recall"] >= 0.9


def test_the_comparison_scores_single_objects_and_scenes_apart():
    table = synthetic_expert_set(n_objects=8, seed=3)
    # Every other row lies in a scene, where good grasps also need clearance.
    n = table.num_rows
    in_scene = np.arange(n) % 2 == 1
    label = table.column("label").to_numpy().copy()
    clearance = table.column("approach_clearance").to_numpy()
    label[in_scene & (clearance < 0)] = 0
    columns = {
        name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names
    }
    columns.update(
        label=label.astype(np.int8),
        scene_id=[f"scene-{i % 3:05d}" if s else None for i, s in enumerate(in_scene)],
        object_id=table.column("object_id").to_pylist(),
        annotator=["test"] * n,
        origin=["import"] * n,
    )
    report = compare_evaluators(expert_table(columns), load_group_costs(), seed=0)
    single, scenes = report["by_domain"]["single"], report["by_domain"]["scenes"]
    assert set(single) == set(scenes) == COMPARED
    whole = report["evaluators"]
    for name in COMPARED:
        # The two domains split the held-out rows, and their accuracies average to the whole.
        assert single[name]["n"] + scenes[name]["n"] == whole[name]["n"]
        correct = single[name]["accuracy"] * single[name]["n"]
        correct += scenes[name]["accuracy"] * scenes[name]["n"]
        assert correct == pytest.approx(whole[name]["accuracy"] * whole[name]["n"])
    assert single["fine"]["n"] == scenes["fine"]["n"]
    # Trained on the single objects' rows alone: the same held-out rows are scored.
    alone = compare_evaluators(expert_table(columns), load_group_costs(), seed=0, train_on="single")
    assert alone["train_on"] == "single" and alone["test_objects"] == report["test_objects"]
    assert alone["by_domain"]["scenes"]["fine"]["n"] == scenes["fine"]["n"]
    with pytest.raises(ValueError, match="train_on is one of"):
        compare_evaluators(expert_table(columns), load_group_costs(), train_on="bins")


def test_expert_sets_import_from_csv_and_refuse_bad_labels(tmp_path):
    good = tmp_path / "labels.csv"
    good.write_text(
        "object_id,x,y,z,phi,label\nmug,0.01,0.0,0.02,0.3,1\nmug,0.0,0.02,0.02,-1.0,0\n"
    )
    table = read_expert_set(good)
    assert table.num_rows == 2 and table.column("annotator").to_pylist() == ["labels"] * 2
    assert table.column("origin").to_pylist() == ["import", "import"]
    assert table.column("epsilon_quality").null_count == 2
    write_expert_set(table, tmp_path / "set.parquet")
    assert read_expert_set(tmp_path / "set.parquet").equals(table)
    bad = tmp_path / "bad.csv"
    bad.write_text("object_id,x,y,z,phi,label\nmug,0.01,0.0,0.02,0.3,2\n")
    with pytest.raises(ExpertSetError, match="labels must be 0 or 1"):
        read_expert_set(bad)
    missing = tmp_path / "missing.csv"
    missing.write_text("object_id,x,label\nmug,0.0,1\n")
    with pytest.raises(ExpertSetError, match="lacks the columns y, z, phi"):
        read_expert_set(missing)


def test_the_retired_rule_is_the_five_metric_and():
    metrics = {name: np.full(5, np.nan) for name in METRIC_NAMES}
    metrics.update(
        antipodal_angle=np.array([0.1, 0.2, 0.3, 0.9, 0.1]),  # closure up to atan(0.8)
        robust_success_rate=np.array([1.0, 0.6, 0.0, 0.0, 1.0]),
        max_shake_level=np.array([4.0, 4.0, 0.0, 0.0, 2.0]),
        twist_success=np.array([1.0, 1.0, 0.0, 0.0, 0.0]),
        center_distance=np.array([0.1, 0.1, 0.1, np.nan, 0.1]),
        sim_success=np.array([1.0, 1.0, 0.0, 0.0, 1.0]),
    )
    # Positive only when every term holds: not robust, or dropped under the shake, is not.
    assert retired_rule_labels(metrics, friction=0.8).tolist() == [1, 0, 0, 0, 0]
    metrics["antipodal_angle"][0] = 0.8  # beyond atan(0.8) = 0.675: out of force closure
    assert retired_rule_labels(metrics, friction=0.8).tolist() == [0, 0, 0, 0, 0]
    assert retired_rule_labels(metrics, friction=1.2).tolist() == [1, 0, 0, 0, 0]


def test_train_and_report_commands_on_an_expert_set(tmp_path, capsys):
    from gmd.services.cli import main

    path = write_expert_set(synthetic_expert_set(seed=2), tmp_path / "set.parquet")
    assert main(["train-evaluator", str(path), "--out", str(tmp_path / "ev")]) == 0
    trained = json.loads(capsys.readouterr().out)
    assert trained["pruning_recall"] >= 0.99
    assert main(["evaluator", "show", str(tmp_path / "ev")]) == 0
    assert json.loads(capsys.readouterr().out)["verified"] is True
    assert main(["evaluator", "report", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["evaluators"]) == COMPARED
    # It says whose labels it scores against, and that the paper's were human experts'.
    assert report["labels"]["rows_by_origin"] == {"import": 480}
    assert "human" in report["paper_labels"]
    votes = report["fine_votes_held_out"]
    assert votes["both"]["accepted"] <= min(votes["xgb"]["accepted"], votes["svm"]["accepted"])
    assert votes["xgb"]["accepted"] - votes["both"]["accepted"] == votes["xgb_accepts_svm_rejects"]
    assert main(["evaluator", "report", str(path)]) == 0
    printed = capsys.readouterr()
    assert "labels: expert set (480 import)" in printed.err
    assert "retired_metric_rule" in printed.out
    # A second training into the same directory is refused, not merged.
    assert main(["train-evaluator", str(path), "--out", str(tmp_path / "ev")]) == 2
    assert "not empty" in capsys.readouterr().err


def judged_set(rates, labels, origins, sim, robust, threshold=0.8):
    n = len(rates)
    columns = {name: np.full(n, np.nan) for name in METRIC_NAMES}
    columns.update(sim_success=np.asarray(sim, float), robust_success_rate=np.asarray(robust))
    return expert_table(
        {
            "object_id": [f"object-{i % 2}" for i in range(n)],
            "x": np.arange(n) * 0.001,
            "y": np.zeros(n),
            "z": np.full(n, 0.02),
            "phi": np.zeros(n),
            "label": np.asarray(labels, np.int8),
            "annotator": ["gmd-mujoco-judge" if o == "reference-auto" else "ada" for o in origins],
            "origin": list(origins),
            "judge_success_rate": np.asarray(rates, float),
            **columns,
        },
        {"protocol": {"success_threshold": threshold}},
    )


def test_the_judges_agreement_with_pybullet_and_with_people_is_reported():
    from gmd.evaluator.training import judge_agreement

    table = judged_set(
        rates=[1.0, 0.9, 0.5, 0.0, 0.85, 0.1],
        labels=[1, 1, 0, 0, 0, 0],  # the people reject the fifth, which the judge accepts
        origins=["reference-auto"] * 4 + ["labelling-page"] * 2,
        sim=[1, 0, 1, 0, 1, 0],
        robust=[1.0, 0.2, 0.8, 0.0, 0.8, 0.0],
    )
    found = judge_agreement(table)
    assert found["judged_rows"] == 6 and found["threshold"] == 0.8
    # judge positives: rows 0, 1, 4; sim positives: 0, 2, 4 -> agree on 0, 3, 4, 5
    assert found["sim_success"]["agreement"] == pytest.approx(4 / 6)
    assert found["sim_success"]["both_positive"] == 2
    # robust >= 0.8: rows 0, 2, 4 -> the same agreement
    assert found["robust_success_rate_0_8"]["agreement"] == pytest.approx(4 / 6)
    assert found["human_rows"] == 2 and found["human_agreement"] == pytest.approx(0.5)


def test_labelled_grasps_take_precedence_over_the_reference_and_keep_its_judge_rate(
    tmp_path, capsys
):
    from gmd.evaluator.expert_set import merge_expert_sets, read_expert_set
    from gmd.services.cli import main

    base = judged_set(
        rates=[1.0, 0.9, 0.0],
        labels=[1, 1, 0],
        origins=["reference-auto"] * 3,
        sim=[1, 1, 0],
        robust=[1.0, 1.0, 0.0],
    )
    human = expert_table(
        {
            "object_id": ["object-1", "object-0"],
            "x": [0.001 + 1e-6, 0.5],  # the second grasp of the base (to 0.1 mm), and a new one
            "y": [0.0, 0.0],
            "z": [0.02, 0.02],
            "phi": [0.0, 0.0],
            "label": np.array([0, 1], np.int8),
            "annotator": ["ada", "ada"],
            "origin": ["import", "import"],
        }
    )
    merged = merge_expert_sets(base, human)
    assert merged.num_rows == 4
    rows = {(r["object_id"], round(r["x"], 4)): r for r in merged.to_pylist()}
    relabelled = rows[("object-1", 0.001)]
    assert relabelled["label"] == 0 and relabelled["annotator"] == "ada"
    assert relabelled["judge_success_rate"] == 0.9 and relabelled["sim_success"] == 1.0
    assert rows[("object-0", 0.5)]["judge_success_rate"] is None
    assert rows[("object-0", 0.0)]["label"] == 1  # untouched
    # The command: the same, through files.
    paths = [write_expert_set(t, tmp_path / f"{n}.parquet") for n, t in (("b", base), ("h", human))]
    out = tmp_path / "merged.parquet"
    assert main(["expert-set", "merge", str(paths[0]), str(paths[1]), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["relabelled"] == 1 and summary["rows"] == 4
    assert summary["rows_by_origin"] == {"import": 2, "reference-auto": 2}
    assert read_expert_set(out).column("label").to_pylist() == merged.column("label").to_pylist()


def test_the_quality_is_calibrated_out_of_fold_and_its_operating_points_nest(trained):
    table, evaluator = trained
    fine, report = evaluator.fine_, evaluator.report_
    reliability = report["quality_reliability"]
    # Out of fold, whole objects held out: the quality says how often such grasps succeed.
    assert reliability["calibration_error"] <= 0.1
    assert sum(b["grasps"] for b in reliability["bins"]) == len(table)
    points = report["operating_points"]
    assert 0 < points["training"] <= points["precision"] <= 1
    held_out = report["operating_points_out_of_fold"]
    positives = int(table.column("label").to_numpy().sum())
    # The training point accepts about as many as there are positives; the precision point
    # fewer, and more precisely.
    assert 0.7 * positives <= held_out["training"]["accepted"] <= 1.3 * positives
    assert held_out["precision"]["precision"] >= held_out["training"]["precision"]
    # The quality rises with the models' mean probability, within [0, 1].
    probabilities = np.linspace(0, 1, 21)
    quality = fine.quality(probabilities, probabilities)
    assert (np.diff(quality) >= 0).all() and quality.min() >= 0 and quality.max() <= 1


def test_each_operating_point_labels_by_the_quality_and_survives_a_save(trained, tmp_path):
    table, evaluator = trained
    X = expert_metrics(table)
    decided = {p: evaluator.decide(X, operating_point=p) for p in ("precision", "training")}
    fine = decided["precision"].stage == "fine"
    assert np.isnan(decided["precision"].quality[~fine]).all()
    assert np.isfinite(decided["precision"].quality[fine]).all()
    threshold = evaluator.report_["operating_points"]
    for point, decision in decided.items():
        assert np.array_equal(decision.label[fine] == 1, decision.quality[fine] >= threshold[point])
    # A lower threshold on the same score: every precision positive is a training positive.
    assert (decided["training"].label >= decided["precision"].label).all()
    loaded = Evaluator.load(evaluator.save(tmp_path / "calibrated"))
    again = loaded.decide(X, operating_point="training")
    assert np.array_equal(again.label, decided["training"].label)
    assert np.allclose(again.quality, decided["training"].quality, equal_nan=True)
    with pytest.raises(ValueError, match="operating point"):
        evaluator.decide(X, operating_point="recall")


def test_an_evaluator_without_a_calibration_keeps_its_votes_and_says_so(trained, tmp_path):
    table, evaluator = trained
    X = expert_metrics(table)
    old = clone(evaluator).fit(X, table.column("label").to_numpy())
    del old.fine_.calibration_, old.fine_.operating_points_
    saved = old.save(tmp_path / "before-issue-31")
    loaded = Evaluator.load(saved)
    votes = loaded.decide(X)
    assert np.isnan(votes.quality).all() and votes.label.sum() > 0
    with pytest.raises(ValueError, match="no calibrated quality"):
        loaded.decide(X, operating_point="training")
    # A job at a quality point is refused before its first object, not object by object.
    from gmd.services.jobs import job_evaluator
    from gmd.workers.params import JobParams

    job_evaluator(JobParams.of(evaluator=str(saved), operating_point="votes"))
    with pytest.raises(ValueError, match="no calibrated quality"):
        job_evaluator(JobParams.of(evaluator=str(saved), operating_point="precision"))
    job_evaluator(JobParams.of(evaluator="provisional", operating_point="training"))


def test_the_shipped_evaluators_training_point_finds_the_judges_share_of_positives():
    from gmd.evaluator.directory import default_evaluator_path
    from gmd.evaluator.expert_set import read_expert_set
    from gmd.evaluator.registry import load_evaluator

    shipped = load_evaluator("default")
    reference = read_expert_set(
        default_evaluator_path().parent / "reference" / "reference-demo.parquet"
    )
    X, y = expert_metrics(reference), reference.column("label").to_numpy()
    labels = {
        p: shipped.decide(X, operating_point=p).label for p in ("votes", "precision", "training")
    }
    # In sample (these are its training rows), so only the sizes are asserted: the training
    # point labels about as many positives as the judge found, several times the others.
    assert 0.7 * y.sum() <= labels["training"].sum() <= 1.3 * y.sum()
    assert labels["training"].sum() > 2 * max(labels["votes"].sum(), labels["precision"].sum())
    report = shipped.report_
    assert report["quality_reliability"]["calibration_error"] <= 0.05
