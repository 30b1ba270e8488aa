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
from gmd.workers.metrics import MetricStore, ObjectContext
from gmd.workers.sampling import Candidates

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
    # Regenerate with: python -m gmd.schema.metrics > docs/metrics.md
    assert DOCS.read_text() == metrics_markdown()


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
