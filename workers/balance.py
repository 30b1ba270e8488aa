"""Balancing the kept grasps (the paper's §4.3): every positive, and as many negatives drawn
half from cheap (coarse) and half from expensive (fine) rejections, with a floor of
negatives for objects with few or no positives."""

from __future__ import annotations

import numpy as np

from gmd.evaluator.decision import COARSE, FINE


def balance(
    labels: np.ndarray, rejected_by: np.ndarray, rng: np.random.Generator, floor: int = 0
) -> np.ndarray:
    """Indices to keep: every positive and as many negatives, half from each rejecting stage,
    and at least ``floor`` negatives where there are that many.

    When one stage has too few negatives, the other makes up the difference, so the count
    of negatives equals the count of positives whenever there are enough negatives at all.
    Where the positives are fewer than ``floor``, the negatives beyond them are the hard
    ones first (the fine stage's rejections: they passed the cheap screen), then the
    coarse stage's, so an object with no positive still keeps ``floor`` negatives.

    Parameters
    ----------
    labels : (n,) int, 1 = positive
    rejected_by : (n,) str, "coarse" or "fine" for negatives
    rng : numpy Generator
    floor : negatives to keep at least (as many as there are)

    Returns
    -------
    keep : (m,) int64, sorted candidate indices
    """
    labels = np.asarray(labels)
    positives = np.flatnonzero(labels == 1)
    coarse = rng.permutation(np.flatnonzero((labels == 0) & (rejected_by == COARSE)))
    fine = rng.permutation(np.flatnonzero((labels == 0) & (rejected_by == FINE)))
    wanted = len(positives)
    from_fine = min(len(fine), wanted - wanted // 2)
    from_coarse = min(len(coarse), wanted - from_fine)
    from_fine = min(len(fine), wanted - from_coarse)
    # Up to the floor: the fine stage's remaining rejections first, then the coarse stage's.
    extra = max(0, floor - from_fine - from_coarse)
    more_fine = min(len(fine) - from_fine, extra)
    from_fine += more_fine
    from_coarse = min(len(coarse), from_coarse + extra - more_fine)
    chosen = [positives, coarse[:from_coarse], fine[:from_fine]]
    return np.sort(np.concatenate(chosen).astype(np.int64))
