"""The provisional rule: labels before a trained evaluator exists.

A grasp is positive when it is in force closure and its nominal trial succeeds. It decides
over a ``MetricSource`` as the evaluator does, and runs the trial only for grasps in force
closure. Its negatives carry the step that rejected them (no force closure: "coarse",
failed trial: "fine"), so balancing can draw half of each.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from gmd.evaluator.decision import COARSE, FINE, PROVISIONAL, Decision, MetricSource, as_source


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


class ProvisionalRule:
    """Force closure and nominal success, as a decider with the evaluator's ``decide``."""

    evaluator_id = PROVISIONAL

    def decide(self, metrics: MetricSource | np.ndarray) -> Decision:
        source = as_source(metrics)
        n = len(source)
        everyone = np.arange(n)
        closure = source.group_values("contacts", everyone)["force_closure"] == 1
        sim_success = np.full(n, np.nan)
        in_closure = np.flatnonzero(closure)
        sim_success[in_closure] = source.group_values("trial", in_closure)["sim_success"]
        labels, rejected_by = provisional_labels(
            {"force_closure": closure.astype(np.float64), "sim_success": sim_success}
        )
        requested = Counter({"contacts": n, "trial": len(in_closure)} if n else {})
        nan = np.full(n, np.nan)
        stage = np.full(n, PROVISIONAL, object)
        return Decision(labels, stage, rejected_by, nan, nan.copy(), +requested)
