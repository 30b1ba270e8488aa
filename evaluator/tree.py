"""The coarse model: a cost-sensitive C4.5-style decision tree with maximum-recall pruning.

Binary splits on continuous features by gain ratio, each candidate split's score divided by
a penalty on the *marginal* cost of its feature on the path: the cost of the feature's
group and of the groups it needs, zero for groups already computed above. Missing values
(NaN, a metric that is undefined for a candidate) follow the branch chosen for them at
training time. Written here because no library has cost-aware splits.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data

LEAF = -1


def split_penalty(marginal_cost: np.ndarray, unit_cost: float, omega: float) -> np.ndarray:
    """Divisor of a split's gain ratio: ``1 + omega * log2(1 + cost / unit_cost)``.

    A logarithm because group costs span seven orders of magnitude (a ray cast against a
    physics trial): a linear penalty would forbid trials outright, this one makes a trial
    split worth taking when its gain ratio is ~14 times that of a free split (omega = 1,
    the cheapest group as the unit). ``omega = 0`` gives plain C4.5.
    """
    return 1.0 + omega * np.log2(1.0 + np.asarray(marginal_cost, float) / unit_cost)


def _entropy(counts: np.ndarray) -> np.ndarray:
    """Entropy in bits of class-count rows (..., k)."""
    total = counts.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(total > 0, counts / total, 0.0)
        terms = np.where(p > 0, -p * np.log2(p), 0.0)
    return terms.sum(axis=-1)


class CostSensitiveTreeClassifier(ClassifierMixin, BaseEstimator):
    """C4.5-style tree whose split choice pays for the features it asks for.

    Parameters
    ----------
    feature_groups : sequence of str, optional, the metric group of each feature; features
        of one group are computed together, so after one is used the others are free
    group_costs : dict str -> float, optional, seconds per candidate of each group
    group_requires : dict str -> tuple of str, optional, groups a group needs first
    group_yields : dict str -> tuple of str, optional, groups a group computes on the way
    omega : float, weight of the cost penalty (0 = plain C4.5)
    max_depth : int
    min_samples_split : int
    min_samples_leaf : int

    Attributes
    ----------
    classes_ : (k,) labels
    tree_ : dict of node arrays: feature, threshold, left, right, nan_left, counts, path_cost
    """

    def __init__(
        self,
        feature_groups=None,
        group_costs=None,
        group_requires=None,
        group_yields=None,
        omega=1.0,
        max_depth=10,
        min_samples_split=2,
        min_samples_leaf=1,
    ):
        self.feature_groups = feature_groups
        self.group_costs = group_costs
        self.group_requires = group_requires
        self.group_yields = group_yields
        self.omega = omega
        self.max_depth = max_depth
        self.min_samples_split = min_samples_split
        self.min_samples_leaf = min_samples_leaf

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True
        return tags

    # -- costs ---------------------------------------------------------------------------

    def _groups(self, n_features: int) -> list[str]:
        if self.feature_groups is None:
            return [f"feature_{i}" for i in range(n_features)]
        groups = list(self.feature_groups)
        if len(groups) != n_features:
            raise ValueError(f"feature_groups has {len(groups)} entries for {n_features} features")
        return groups

    def marginal_cost(self, feature: int, computed: frozenset[str]) -> float:
        """Seconds per candidate to obtain ``feature`` when ``computed`` groups are known."""
        group = self.feature_groups_[feature]
        return sum(self._costs.get(g, 0.0) for g in self._closure(group) - computed)

    def _closure(self, group: str) -> set[str]:
        """The group and every group it needs, transitively."""
        requires = self.group_requires or {}
        seen, todo = set(), [group]
        while todo:
            g = todo.pop()
            if g not in seen:
                seen.add(g)
                todo.extend(requires.get(g, ()))
        return seen

    def _after(self, group: str, computed: frozenset[str]) -> frozenset[str]:
        """Groups known once ``group`` was computed on top of ``computed``."""
        yields = self.group_yields or {}
        known = set(computed) | self._closure(group)
        for g in list(known):
            known.update(yields.get(g, ()))
        return frozenset(known)

    # -- fit -----------------------------------------------------------------------------

    def fit(self, X, y):
        X, y = validate_data(self, X, y, ensure_all_finite="allow-nan", dtype=np.float64)
        check_classification_targets(y)
        self.classes_, encoded = np.unique(y, return_inverse=True)
        n_features = X.shape[1]
        self.feature_groups_ = self._groups(n_features)
        self._costs = dict(self.group_costs or {})
        positive = [c for c in self._costs.values() if c > 0]
        self.unit_cost_ = min(positive) if positive else 1.0
        if self.omega < 0:
            raise ValueError(f"omega must be >= 0, got {self.omega}")
        nodes: dict[str, list] = {
            k: [] for k in ("feature", "threshold", "left", "right", "nan_left", "counts", "cost")
        }
        k = len(self.classes_)

        def add(counts, cost) -> int:
            defaults = (LEAF, np.nan, LEAF, LEAF, True, counts, cost)
            for key, value in zip(nodes, defaults, strict=True):
                nodes[key].append(value)
            return len(nodes["feature"]) - 1

        stack = [(np.arange(len(y)), 0, frozenset(), None, None)]
        while stack:
            rows, depth, computed, parent, side = stack.pop()
            counts = np.bincount(encoded[rows], minlength=k).astype(np.float64)
            spent = sum(self._costs.get(g, 0.0) for g in computed)
            node = add(counts, spent)
            if parent is not None:
                nodes[side][parent] = node
            if (
                depth >= self.max_depth
                or len(rows) < self.min_samples_split
                or np.count_nonzero(counts) < 2
            ):
                continue
            best = self._best_split(X[rows], encoded[rows], k, computed)
            if best is None:
                continue
            feature, threshold, nan_left = best
            values = X[rows, feature]
            goes_left = np.where(np.isnan(values), nan_left, values <= threshold)
            nodes["feature"][node] = feature
            nodes["threshold"][node] = threshold
            nodes["nan_left"][node] = nan_left
            after = self._after(self.feature_groups_[feature], computed)
            stack.append((rows[~goes_left], depth + 1, after, node, "right"))
            stack.append((rows[goes_left], depth + 1, after, node, "left"))
        self.tree_ = {
            "feature": np.array(nodes["feature"], np.int64),
            "threshold": np.array(nodes["threshold"], np.float64),
            "left": np.array(nodes["left"], np.int64),
            "right": np.array(nodes["right"], np.int64),
            "nan_left": np.array(nodes["nan_left"], bool),
            "counts": np.array(nodes["counts"], np.float64).reshape(-1, k),
            "path_cost": np.array(nodes["cost"], np.float64),
        }
        self.leaf_class_ = self.tree_["counts"].argmax(axis=1)
        return self

    def _best_split(self, X, y, k, computed):
        """Per feature the threshold of highest information gain (as C4.5 does for continuous
        attributes: gain ratio over thresholds would favour slicing off tiny groups); across
        features the best gain ratio divided by the cost penalty."""
        n = len(y)
        parent_entropy = _entropy(np.bincount(y, minlength=k).astype(float))
        onehot = np.eye(k)[y]
        found = []  # (gain, score, feature, threshold, nan_left)
        for feature in range(X.shape[1]):
            values = X[:, feature]
            known = ~np.isnan(values)
            if known.sum() < 2:
                continue
            order = np.argsort(values[known], kind="stable")
            sorted_values = values[known][order]
            cumulative = np.cumsum(onehot[known][order], axis=0)  # left counts after i
            cuts = np.flatnonzero(sorted_values[1:] > sorted_values[:-1])  # left = [0..cut]
            if len(cuts) == 0:
                continue
            left = cumulative[cuts]
            right = cumulative[-1] - left
            missing = onehot[~known].sum(axis=0)
            penalty = split_penalty(
                self.marginal_cost(feature, computed), self.unit_cost_, self.omega
            )
            for nan_left in (True, False) if (~known).any() else (True,):
                lc = left + missing if nan_left else left
                rc = right if nan_left else right + missing
                n_left, n_right = lc.sum(axis=1), rc.sum(axis=1)
                ok = (n_left >= self.min_samples_leaf) & (n_right >= self.min_samples_leaf)
                if not ok.any():
                    continue
                gain = parent_entropy - (n_left * _entropy(lc) + n_right * _entropy(rc)) / n
                gain = np.where(ok, gain, -np.inf)
                i = int(np.argmax(gain))
                if gain[i] <= 1e-12:
                    continue
                split_info = _entropy(np.array([n_left[i], n_right[i]]))
                threshold = (sorted_values[cuts[i]] + sorted_values[cuts[i] + 1]) / 2
                score = gain[i] / split_info / penalty
                found.append((gain[i], score, feature, float(threshold), nan_left))
        if not found:
            return None
        best = max(found, key=lambda f: (f[1], -f[2]))
        return best[2], best[3], best[4]

    # -- predict -------------------------------------------------------------------------

    def apply(self, X) -> np.ndarray:
        """(n,) index of the leaf each row reaches."""
        check_is_fitted(self, "tree_")
        X = validate_data(self, X, reset=False, ensure_all_finite="allow-nan", dtype=np.float64)
        tree = self.tree_
        node = np.zeros(len(X), np.int64)
        active = tree["feature"][node] != LEAF
        while active.any():
            rows = np.flatnonzero(active)
            at = node[rows]
            values = X[rows, tree["feature"][at]]
            goes_left = np.where(
                np.isnan(values), tree["nan_left"][at], values <= tree["threshold"][at]
            )
            node[rows] = np.where(goes_left, tree["left"][at], tree["right"][at])
            active = tree["feature"][node] != LEAF
        return node

    def predict_proba(self, X) -> np.ndarray:
        check_is_fitted(self, "tree_")
        counts = self.tree_["counts"][self.apply(X)]
        return counts / counts.sum(axis=1, keepdims=True)

    def predict(self, X) -> np.ndarray:
        check_is_fitted(self, "tree_")
        return self.classes_[self.leaf_class_[self.apply(X)]]

    # -- maximum-recall pruning -------------------------------------------------------------

    def prune_for_recall(self, X, y, target_recall=0.99, positive=1):
        """Make leaves say "positive" until held-out recall reaches ``target_recall``.

        A coarse negative can never be recovered by the fine stage, so negative leaves are
        turned positive, the ones holding the most held-out positives per held-out row
        first (training density breaks ties and covers leaves no held-out row reached),
        until the held-out recall of ``positive`` is at least the target. Then subtrees
        whose leaves all agree are collapsed, so prediction asks for fewer metrics.

        Returns
        -------
        self, with ``recall_`` and ``pruned_leaves_`` set
        """
        check_is_fitted(self, "tree_")
        y = np.asarray(y)
        where = np.flatnonzero(self.classes_ == positive)
        if len(where) == 0:
            raise ValueError(f"class {positive!r} was not seen in training")
        pos = int(where[0])
        leaves = self.apply(X)
        is_pos = y == positive
        n_nodes = len(self.tree_["feature"])
        held_pos = np.bincount(leaves[is_pos], minlength=n_nodes).astype(float)
        held_all = np.bincount(leaves, minlength=n_nodes).astype(float)
        counts = self.tree_["counts"]
        train_density = counts[:, pos] / counts.sum(axis=1)
        total = max(is_pos.sum(), 1)
        flipped = 0

        def recall() -> float:
            return float(held_pos[self.leaf_class_ == pos].sum() / total)

        candidates = np.flatnonzero((self.tree_["feature"] == LEAF) & (self.leaf_class_ != pos))
        with np.errstate(divide="ignore", invalid="ignore"):
            density = np.where(held_all > 0, held_pos / held_all, 0.0)
        order = candidates[np.lexsort((-train_density[candidates], -density[candidates]))]
        for leaf in order:
            if recall() >= target_recall:
                break
            if held_pos[leaf] == 0 and train_density[leaf] == 0:
                continue
            self.leaf_class_[leaf] = pos
            flipped += 1
        self.recall_ = recall()
        self.pruned_leaves_ = flipped
        self._collapse()
        return self

    def _collapse(self) -> None:
        tree = self.tree_

        def visit(node: int) -> int | None:
            """Class every leaf below ``node`` predicts, or None if they differ."""
            if tree["feature"][node] == LEAF:
                return int(self.leaf_class_[node])
            left, right = visit(tree["left"][node]), visit(tree["right"][node])
            if left is not None and left == right:
                tree["feature"][node] = LEAF
                self.leaf_class_[node] = left
                return left
            return None

        visit(0)
