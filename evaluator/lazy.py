"""The lazy engine: candidates walk the coarse tree, and a metric group is computed only for
the candidates standing at a node that asks for it.

The engine knows nothing of how metrics are computed: it is handed ``metric_values(group,
indices) -> {metric: (len(indices),) array}``, which the worker pipeline backs with its
``MetricStore`` (computing the group there only where it is missing). ``Evaluator.decide``
drives it; nothing else needs to.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gmd.evaluator.tree import LEAF, CostSensitiveTreeClassifier

MetricValues = Callable[[str, np.ndarray], dict[str, np.ndarray]]


@dataclass
class LazyResult:
    """Where each candidate ended and what it took.

    Attributes
    ----------
    leaf : (n,) int64, the tree node each candidate reached
    label : (n,) the tree's class at that leaf
    asked : dict group -> (n,) bool, the candidates the group was asked for
    exhaustive : int, group computations of computing every group for every candidate
    """

    leaf: np.ndarray
    label: np.ndarray
    asked: dict[str, np.ndarray] = field(default_factory=dict)
    exhaustive: int = 0

    @property
    def requested(self) -> Counter[str]:
        """Group -> distinct candidates the group was asked for."""
        return Counter({group: int(seen.sum()) for group, seen in self.asked.items()})

    @property
    def saved(self) -> int:
        return self.exhaustive - sum(self.requested.values())


def walk(
    tree: CostSensitiveTreeClassifier,
    feature_names: list[str],
    feature_groups: list[str],
    n_candidates: int,
    metric_values: MetricValues,
) -> LazyResult:
    """Send ``n_candidates`` through ``tree`` level by level, asking only for what is needed.

    At each level the nodes that need the same group are served by one call, so the group's
    computation stays batched.
    """
    nodes = tree.tree_
    leaf = np.zeros(n_candidates, np.int64)
    asked: dict[str, np.ndarray] = {}
    frontier = {0: np.arange(n_candidates)} if n_candidates else {}
    while frontier:
        by_group: dict[str, list[int]] = {}
        for node, rows in frontier.items():
            if nodes["feature"][node] == LEAF or len(rows) == 0:
                leaf[rows] = node
            else:
                by_group.setdefault(feature_groups[nodes["feature"][node]], []).append(node)
        next_frontier: dict[int, np.ndarray] = {}
        for group, group_nodes in by_group.items():
            rows = np.concatenate([frontier[node] for node in group_nodes])
            values = metric_values(group, rows)
            seen = asked.setdefault(group, np.zeros(n_candidates, bool))
            seen[rows] = True
            start = 0
            for node in group_nodes:
                part = frontier[node]
                column = values[feature_names[nodes["feature"][node]]][start : start + len(part)]
                start += len(part)
                goes_left = np.where(
                    np.isnan(column), nodes["nan_left"][node], column <= nodes["threshold"][node]
                )
                next_frontier[int(nodes["left"][node])] = part[goes_left]
                next_frontier[int(nodes["right"][node])] = part[~goes_left]
        frontier = next_frontier
    return LazyResult(
        leaf=leaf,
        label=tree.classes_[tree.leaf_class_[leaf]],
        asked=asked,
        exhaustive=n_candidates * len(set(feature_groups)),
    )
