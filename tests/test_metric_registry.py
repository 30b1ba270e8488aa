from pathlib import Path

import numpy as np
import pytest

from gmd.schema.metrics import (
    GROUP_SPECS,
    HIGHER,
    LOWER,
    METRIC_NAMES,
    METRIC_SPECS,
    NEITHER,
    PRIORI_GROUPS,
    metrics_markdown,
    resolve_groups,
)
from gmd.schema.tables import GRASPS_SCHEMA
from gmd.workers.gripper import GripperSpec
from gmd.workers.metric_context import ObjectContext
from gmd.workers.metrics import MetricStore, documented_parameters, metrics_reference
from gmd.workers.sampling import Candidates
from gmd.workers.trials import TrialParams

from .helpers import box_on_table

DOCS = Path(__file__).resolve().parents[1] / "docs" / "metrics.md"


def test_every_metric_has_a_group_unit_direction_and_definition():
    assert len(METRIC_NAMES) == 36
    assert sum(len(GROUP_SPECS[g].metrics) for g in PRIORI_GROUPS) == 16
    for name, spec in METRIC_SPECS.items():
        assert spec.group in GROUP_SPECS and name in GROUP_SPECS[spec.group].names
        assert spec.unit and spec.definition and spec.reference, name
        assert spec.better in (HIGHER, LOWER, NEITHER), name
    columns = [f.name for f in GRASPS_SCHEMA if f.name in METRIC_SPECS]
    assert columns == list(METRIC_NAMES)
    for field in GRASPS_SCHEMA:
        if field.name in METRIC_SPECS:
            assert field.metadata[b"unit"].decode() == METRIC_SPECS[field.name].unit


def test_metrics_page_is_generated_from_the_registry():
    # Regenerate with: python -m gmd.workers.metrics > docs/metrics.md
    assert DOCS.read_text() == metrics_reference()


def test_the_metrics_page_states_the_numbers_the_code_runs_with():
    page = metrics_reference()
    trial = TrialParams()
    assert f"at {trial.shake_frequency:g} Hz" in page
    assert f"lifts {trial.lift_height * 100:g} cm ({trial.lift_steps} steps)" in page
    assert f"to {np.degrees(trial.twist_angle):.0f}° and back" in page
    assert "Appendix" not in page
    # A different parameter shows in the page: the text is filled from the parameters.
    changed = metrics_markdown({**documented_parameters(), "shake_frequency": "7"})
    assert "at 7 Hz" in changed and "at 7 Hz" not in page


def test_group_names_resolve_with_their_requirements():
    assert resolve_groups("priori") == PRIORI_GROUPS
    assert resolve_groups("wrench") == ("contacts", "wrench")
    assert set(resolve_groups("contrastive")) == {
        "contacts",
        "trial",
        "robust_priori",
        "robust_trials",
        "contrastive",
    }
    assert resolve_groups("all") == tuple(GROUP_SPECS)
    with pytest.raises(ValueError, match="unknown metric group 'friction'"):
        resolve_groups("priori,friction")


def _box_store(private_cache, n=6):
    mesh = box_on_table((0.04, 0.06, 0.05))
    phis = np.linspace(-np.pi / 2, np.pi / 2, n, endpoint=False)
    centers = np.tile([0.0, 0.0, 0.025], (n, 1))
    context = ObjectContext(
        mesh,
        Candidates(centers, phis),
        np.array([0.0, 0.0, 0.025]),
        0.06,
        "",
        np.eye(4),
        GripperSpec(),
        object_id="box",
    )
    return MetricStore(context)


def test_asking_for_a_metric_computes_its_group_once_and_only_where_asked(private_cache):
    store = _box_store(private_cache)
    epsilon = store.metric("epsilon_quality", [0, 2])
    assert np.all(np.isfinite(epsilon))
    # The wrench group needed contacts, for the same two candidates only.
    assert store.computed == {"contacts": 2, "wrench": 2}
    assert np.isnan(store.values["epsilon_quality"][[1, 3, 4, 5]]).all()
    assert np.isnan(store.values["grasp_width"][[1, 3, 4, 5]]).all()
    # Asking again computes nothing; asking for more computes only the new candidates.
    assert len(store.compute("wrench", [0, 2])) == 0
    store.metric("wrench_volume", [0, 1, 2])
    assert store.computed == {"contacts": 3, "wrench": 3}
    np.testing.assert_array_equal(store.values["epsilon_quality"][[0, 2]], epsilon)


def test_every_metric_of_the_reference_set_carries_information_of_its_own():
    """Over the shipped reference set (every metric for a stratified pool of grasps per
    object): no metric takes one value (null counted as one) on more than 99 % of the rows,
    and no pair has |Spearman rho| above 0.98 over the rows where both are defined."""
    import pyarrow.parquet as pq
    from scipy.stats import spearmanr

    from gmd.evaluator.expert_set import default_reference_path

    table = pq.read_table(default_reference_path())
    values = {
        name: table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
        for name in METRIC_NAMES
    }
    n = table.num_rows
    for name, column in values.items():
        keys = np.where(np.isnan(column), np.inf, column)
        _, counts = np.unique(keys, return_counts=True)
        assert counts.max() <= 0.99 * n, (name, counts.max() / n)
    names = list(values)
    for i, first in enumerate(names):
        for second in names[i + 1 :]:
            both = np.isfinite(values[first]) & np.isfinite(values[second])
            a, b = values[first][both], values[second][both]
            # A metric constant where the other is defined (max_shake_level where the shake
            # ran) has no rank correlation with it.
            if both.sum() < 30 or np.ptp(a) == 0 or np.ptp(b) == 0:
                continue
            rho = spearmanr(a, b).statistic
            assert not abs(rho) > 0.98, (first, second, rho)
