"""The cost-sensitive coarse tree, its pruning and the lazy engine that walks it."""

from collections import Counter

import numpy as np
import pytest
from sklearn.utils.estimator_checks import parametrize_with_checks

from gmd.evaluator.lazy import walk
from gmd.evaluator.tree import CostSensitiveTreeClassifier

CHEAP, DEAR = 1e-6, 1e-2


@parametrize_with_checks(
    [
        CostSensitiveTreeClassifier(),
        CostSensitiveTreeClassifier(omega=2.0, max_depth=3, min_samples_leaf=2),
    ]
)
def test_scikit_learn_compatible(estimator, check):
    check(estimator)


def _signal(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.normal(size=n)
    y = (truth > 0).astype(int)
    return rng, truth, y


def test_a_cost_penalty_moves_the_root_split_to_the_cheap_feature():
    rng, truth, y = _signal()
    cheap = truth + rng.normal(0, 0.35, len(truth))
    dear = truth + rng.normal(0, 0.2, len(truth))  # a little better, much dearer
    X = np.column_stack([cheap, dear])
    params = dict(feature_groups=["cheap", "dear"], group_costs={"cheap": CHEAP, "dear": DEAR})
    plain = CostSensitiveTreeClassifier(omega=0.0, max_depth=1, **params).fit(X, y)
    costly = CostSensitiveTreeClassifier(omega=1.0, max_depth=1, **params).fit(X, y)
    assert plain.tree_["feature"][0] == 1
    assert costly.tree_["feature"][0] == 0


def test_a_feature_is_free_below_a_split_on_its_own_group():
    # Two features measure the same thing: "sharp" (dear group) well, "blurred" (cheap) badly.
    rng = np.random.default_rng(1)
    signal = rng.normal(size=3000)
    y = (signal > 0).astype(int)
    X = np.column_stack(
        [
            rng.normal(size=3000),
            signal + rng.normal(0, 0.1, 3000),
            signal + rng.normal(0, 0.6, 3000),
        ]
    )
    tree = CostSensitiveTreeClassifier(
        feature_groups=["dear", "dear", "cheap"],
        group_costs={"dear": DEAR, "cheap": CHEAP},
        omega=1.0,
    ).fit(X, y)
    k = 2
    # Nothing computed yet: the sharp feature costs its group and the blurred one wins.
    assert tree._best_split(X, y, k, frozenset())[0] == 2
    # Below a split on feature 0 the dear group is paid for: the sharp feature is free.
    assert tree._best_split(X, y, k, frozenset({"dear"}))[0] == 1
    assert tree.marginal_cost(1, frozenset({"dear"})) == 0.0
    assert tree.marginal_cost(1, frozenset()) == DEAR
    # The fitted tree charges each node the groups computed on its path.
    nodes = tree.tree_
    root_group = tree.feature_groups_[nodes["feature"][0]]
    child = nodes["left"][0]
    assert nodes["path_cost"][0] == 0.0
    assert nodes["path_cost"][child] == pytest.approx({"dear": DEAR, "cheap": CHEAP}[root_group])


def test_marginal_cost_adds_required_groups_and_drops_yielded_ones():
    tree = CostSensitiveTreeClassifier(
        feature_groups=["a", "b", "c"],
        group_costs={"a": 1.0, "b": 2.0, "c": 4.0},
        group_requires={"b": ("a",)},
        group_yields={"c": ("b",)},
    ).fit(np.random.default_rng(0).normal(size=(40, 3)), np.arange(40) % 2)
    assert tree.marginal_cost(1, frozenset()) == 3.0
    assert tree.marginal_cost(1, frozenset({"a"})) == 2.0
    assert tree.marginal_cost(1, tree._after("c", frozenset())) == 1.0


def _noisy(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 4))
    score = X[:, 0] + 0.5 * X[:, 1] + rng.normal(0, 0.8, n)
    return X, (score > 1.0).astype(int)


def test_pruning_reaches_the_target_recall_on_held_out_data():
    X, y = _noisy(6000, 0)
    X_held, y_held = _noisy(3000, 1)
    tree = CostSensitiveTreeClassifier(max_depth=6, min_samples_leaf=10).fit(X, y)
    recall = lambda t, A, b: np.mean(t.predict(A)[b == 1] == 1)  # noqa: E731
    assert recall(tree, X_held, y_held) < 0.95
    tree.prune_for_recall(X_held, y_held, target_recall=0.99)
    assert tree.recall_ >= 0.99
    assert recall(tree, X_held, y_held) >= 0.99
    # Still a screen, not "everything is positive".
    assert np.mean(tree.predict(X_held)) < 0.8
    X_new, y_new = _noisy(3000, 2)
    assert recall(tree, X_new, y_new) >= 0.97


def test_the_lazy_walk_gives_the_trees_labels_and_asks_for_less():
    X, y = _noisy(6000, 3)
    groups = ["g0", "g1", "g2", "g3"]
    tree = CostSensitiveTreeClassifier(
        feature_groups=groups,
        group_costs={g: c for g, c in zip(groups, (1e-6, 2e-6, 1e-3, 1e-2), strict=True)},
        max_depth=5,
        min_samples_leaf=10,
    ).fit(X, y)
    tree.prune_for_recall(*_noisy(2000, 4), target_recall=0.99)
    X_new, _ = _noisy(5000, 5)
    asked: dict = {}

    def metric_values(group, rows):
        asked.setdefault(group, set()).update(rows.tolist())
        column = groups.index(group)
        return {f"m{column}": X_new[rows, column]}

    result = walk(tree, [f"m{i}" for i in range(4)], groups, len(X_new), metric_values)
    np.testing.assert_array_equal(result.label, tree.predict(X_new))
    np.testing.assert_array_equal(result.leaf, tree.apply(X_new))
    assert result.requested == Counter({g: len(rows) for g, rows in asked.items()})
    # The root's group is asked for every candidate; another only where a path needs it.
    root_group = groups[tree.tree_["feature"][0]]
    assert result.requested[root_group] == len(X_new)
    assert len(result.requested) >= 2
    assert min(result.requested.values()) < len(X_new)
    assert result.saved == result.exhaustive - sum(result.requested.values()) > 0


def test_missing_values_follow_the_branch_learnt_for_them():
    rng = np.random.default_rng(0)
    x = rng.normal(size=400)
    y = (x > 0).astype(int)
    # Half the negatives have the metric undefined: missing means negative here.
    x[np.flatnonzero(y == 0)[::2]] = np.nan
    tree = CostSensitiveTreeClassifier(max_depth=2).fit(x[:, None], y)
    assert tree.predict(np.array([[np.nan]]))[0] == 0
    assert tree.predict(np.array([[2.0], [-2.0]])).tolist() == [1, 0]
    with pytest.raises(ValueError, match="omega"):
        CostSensitiveTreeClassifier(omega=-1).fit(x[:, None], y)
