"""The quality experiment's statistics: Wilson intervals of success rates, exact sign tests
of paired outcomes, and shares estimated from a stratified sample."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import binomtest, norm


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (scipy's ``binomtest``)."""
    if n == 0:
        return (0.0, 1.0)
    interval = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return (float(interval.low), float(interval.high))


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test of paired outcomes (ties dropped): the chance of a split at
    least this uneven if both were equally good."""
    if wins + losses == 0:
        return 1.0
    return float(binomtest(wins, wins + losses, 0.5).pvalue)


def stratified_share(
    cells: np.ndarray, sampled: np.ndarray, values: np.ndarray, include
) -> dict[str, Any]:
    """The share of a population of grasps with a property, from a sample stratified by cell.

    Parameters
    ----------
    cells : (n,) int, every grasp's cell; sampled : (k,) int, indices of the judged grasps
    values : (k,) 0/1, the property of each judged grasp
    include : the cells the population is made of

    Returns
    -------
    share : ``estimate`` (each cell's sample share weighted by its size), its normal
        ``interval_95`` (the stratified variance with the finite-population correction,
        clipped to [0, 1]; a cell's variance uses its share as (x + 1) / (n + 2), so that a
        cell whose few judged grasps all agree is not taken as certain, unless all of it
        was judged), ``grasps`` in the population and ``judged`` of them
    """
    include = [c for c in include if (cells == c).any()]
    sizes = np.array([(cells == c).sum() for c in include], np.float64)
    total = sizes.sum()
    if total == 0:
        return {"estimate": None, "interval_95": None, "grasps": 0, "judged": 0}
    estimate = variance = 0.0
    judged = 0
    for c, size in zip(include, sizes, strict=True):
        chosen = values[cells[sampled] == c].astype(np.float64)
        n = len(chosen)
        judged += n
        mean = chosen.mean()
        estimate += size / total * mean
        smoothed = (chosen.sum() + 1) / (n + 2)
        variance += (size / total) ** 2 * smoothed * (1 - smoothed) / n * (1 - n / size)
    half = float(norm.ppf(0.975) * np.sqrt(variance))
    return {
        "estimate": float(estimate),
        "interval_95": [max(0.0, estimate - half), min(1.0, estimate + half)],
        "grasps": int(total),
        "judged": judged,
    }
