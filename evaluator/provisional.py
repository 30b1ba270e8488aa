"""The provisional rule: labels before a trained evaluator exists.

A grasp is positive when it is in force closure and its nominal trial succeeds. It decides
over a ``MetricSource`` as the evaluator does, and runs the trial only for grasps in force
closure. Its negatives carry the step that rejected them (no force closure: "coarse",
failed trial: "fine"), so balancing can draw half of each.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from gmd.evaluator.decision import (
    COARSE,
    FINE,
    PROVISIONAL,
    Decision,
    FillIn,
    MetricSource,
    as_source,
)
from gmd.schema.metrics import in_force_closure


def provisional_labels(
    metrics: dict[str, np.ndarray], friction: float
) -> tuple[np.ndarray, np.ndarray]:
    """The provisional label: positive when in force closure and the nominal trial succeeds.

    Parameters
    ----------
    metrics : dict of (n,) float64, needs ``antipodal_angle`` and ``sim_success``; a NaN
        ``sim_success`` (no trial was run) does not veto, so a run without trials labels by
        force closure alone
    friction : float, the gripper's friction coefficient (force closure: ``antipodal_angle
        <= atan(friction)``)

    Returns
    -------
    labels : (n,) int8, 1 = positive
    rejected_by : (n,) object, for negatives "coarse" (no force closure, rejected without a
        trial) or "fine" (in force closure, failed the trial); "" for positives
    """
    closure = in_force_closure(metrics["antipodal_angle"], friction)
    trial = metrics["sim_success"]
    success = (trial == 1) | np.isnan(trial)
    labels = (closure & success).astype(np.int8)
    rejected_by = np.where(labels == 1, "", np.where(closure, FINE, COARSE)).astype(object)
    return labels, rejected_by


class ProvisionalRule:
    """Force closure and nominal success, as a decider with the evaluator's ``decide``.

    Parameters
    ----------
    friction : float, the gripper's friction coefficient
    """

    evaluator_id_ = PROVISIONAL
    content_hash_ = ""

    def __init__(self, friction: float = 0.8):
        self.friction = friction

    def check_operating_point(self, operating_point: str) -> None:
        """Every point is accepted: the rule has no graded score and ignores it."""

    def decide(
        self,
        metrics: MetricSource | np.ndarray,
        fill_in: FillIn | None = None,
        sequential: bool = True,
        operating_point: str = "votes",
    ) -> Decision:
        """Label every candidate of ``metrics``, asking for the trial only where a grasp is
        in force closure. ``fill_in``, ``sequential`` and ``operating_point`` are the
        evaluator's: the rule has no coarse stage whose positives a budget could pick among,
        no noisy trials and no graded score, so it labels every grasp and ignores them (its
        grasps' quality is NaN)."""
        source = as_source(metrics)
        n = len(source)
        everyone = np.arange(n)
        antipodal = source.group_values("contacts", everyone)["antipodal_angle"]
        sim_success = np.full(n, np.nan)
        in_closure = np.flatnonzero(in_force_closure(antipodal, self.friction))
        sim_success[in_closure] = source.group_values("trial", in_closure)["sim_success"]
        labels, rejected_by = provisional_labels(
            {"antipodal_angle": antipodal, "sim_success": sim_success}, self.friction
        )
        requested = Counter({"contacts": n, "trial": len(in_closure)} if n else {})
        nan = np.full(n, np.nan)
        stage = np.full(n, PROVISIONAL, object)
        return Decision(labels, stage, rejected_by, nan, nan.copy(), +requested)
