"""Labels before a trained evaluator exists, and the balancing of negatives (the paper's §4.3).

The provisional rule is force closure and simulated success; a later trained evaluator
replaces it. Rejections carry the stage that made them so balancing can draw negatives
half from cheap (coarse) and half from expensive (fine) rejections.
"""

from __future__ import annotations

import numpy as np

COARSE, FINE = "coarse", "fine"


def provisional_labels(metrics: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The provisional label: positive when in force closure and the nominal trial succeeds.

    Parameters
    ----------
    metrics : dict of (n,) float64, needs ``force_closure`` and ``sim_success``; a NaN
        ``sim_success`` (no trial was run) does not veto, so a run without trials labels by
        force closure alone

    Returns
    -------
    labels : (n,) int8, 1 = positive
    rejected_by : (n,) object, for negatives "coarse" (no force closure, rejected without a
        trial) or "fine" (in force closure, failed the trial); "" for positives
    """
    closure = metrics["force_closure"] == 1
    trial = metrics["sim_success"]
    success = (trial == 1) | np.isnan(trial)
    labels = (closure & success).astype(np.int8)
    rejected_by = np.where(labels == 1, "", np.where(closure, FINE, COARSE)).astype(object)
    return labels, rejected_by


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
