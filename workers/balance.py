"""Balancing the kept grasps (the paper's §4.3): every positive, and as many negatives drawn
half from cheap (coarse) and half from expensive (fine) rejections."""

from __future__ import annotations

import numpy as np

from gmd.evaluator.decision import COARSE, FINE


def balance(labels: np.ndarray, rejected_by: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices to keep: every positive and as many negatives, half from each rejecting stage.

    When one stage has too few negatives, the other makes up the difference, so the count
    of negatives equals the count of positives whenever there are enough negatives at all.

    Parameters
    ----------
    labels : (n,) int, 1 = positive
    rejected_by : (n,) str, "coarse" or "fine" for negatives
    rng : numpy Generator

    Returns
    -------
    keep : (m,) int64, sorted candidate indices
    """
    labels = np.asarray(labels)
    positives = np.flatnonzero(labels == 1)
    coarse = np.flatnonzero((labels == 0) & (rejected_by == COARSE))
    fine = np.flatnonzero((labels == 0) & (rejected_by == FINE))
    wanted = len(positives)
    from_fine = min(len(fine), wanted - wanted // 2)
    from_coarse = min(len(coarse), wanted - from_fine)
    from_fine = min(len(fine), wanted - from_coarse)
    chosen = [
        positives,
        rng.choice(coarse, size=from_coarse, replace=False),
        rng.choice(fine, size=from_fine, replace=False),
    ]
    return np.sort(np.concatenate(chosen).astype(np.int64))
