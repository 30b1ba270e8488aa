"""Where a job's fill-in budget goes: which of an object's coarse positives get every metric
and the fine stage's verdict (``gmd.evaluator.decision.FillIn``).

``ranked`` (the default) spends the budget where positives are. Each round first takes the
unlabelled coarse positives next to a grasp confirmed in an earlier round (centre within
``NEIGHBOUR_STEPS`` grid steps, axis within as many angle steps): a local search around good
grasps over the dense grid, in the spirit of GQ-CNN's cross-entropy refinement around its
best samples, but on candidates whose cheap metrics are already known. The rest of a round
goes to the best-ranked by the fine stage's score on what the coarse walk knows of them.
Rounds go on until the budget is spent or the object has ``fill_in_target`` positives.

``even`` spreads the budget evenly over position and angle in one round (``diverse_subset``):
the choice before ranking, kept for side-by-side measurement.

Every choice is seeded per object (ties broken by a permutation drawn from the object's own
generator), so a resumed job fills in the same grasps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gmd.workers.sampling import Candidates, diverse_subset

# A confirmed positive's neighbours: within this many grid steps and angle steps of it.
NEIGHBOUR_STEPS = 2
# Rounds per budget: enough for the refinement to follow what earlier rounds found, few
# enough that each round's trials still run as a batch.
ROUNDS = 4
# The smallest round: below it a batch of trials costs more per grasp than it saves.
MIN_ROUND = 4


@dataclass(frozen=True)
class RankedFillIn:
    """The ranked and refined fill-in of one object's candidates (module docstring).

    Attributes
    ----------
    candidates : the object's (centred) candidates
    budget : grasps filled in at most
    target : stop once this many are positive; 0 spends the whole budget
    radius : metres, a neighbour's centre distance at most (in the grasp plane)
    turn : radians, a neighbour's axis turn at most (axes pi apart are the same grasp)
    tiebreak : (len(candidates),) float64, the object's seeded order among equal scores
    """

    candidates: Candidates
    budget: int
    target: int
    radius: float
    turn: float
    tiebreak: np.ndarray

    @classmethod
    def for_job(
        cls,
        candidates: Candidates,
        budget: int,
        target: int,
        grid_step: float,
        n_angles: int,
        rng: np.random.Generator,
    ) -> RankedFillIn:
        return cls(
            candidates,
            budget,
            target,
            radius=NEIGHBOUR_STEPS * grid_step * (1 + 1e-6),
            turn=NEIGHBOUR_STEPS * np.pi / n_angles * (1 + 1e-6),
            tiebreak=rng.random(len(candidates)),
        )

    @property
    def round_size(self) -> int:
        return max(MIN_ROUND, -(-self.budget // ROUNDS))

    def next_round(
        self, passed: np.ndarray, prior: np.ndarray, filled: np.ndarray, labels: np.ndarray
    ) -> np.ndarray:
        left = self.budget - len(filled)
        if left <= 0 or (self.target and int(np.sum(labels)) >= self.target):
            return np.zeros(0, np.int64)
        is_open = ~np.isin(passed, filled)
        candidates, score = passed[is_open], np.nan_to_num(prior[is_open], nan=-1.0)
        near = self.near(candidates, filled[np.asarray(labels) == 1])
        # Neighbours of confirmed positives first, then by score, then the seeded order.
        order = np.lexsort((self.tiebreak[candidates], -score, ~near))
        return candidates[order[: min(self.round_size, left)]]

    def near(self, indices: np.ndarray, positives: np.ndarray) -> np.ndarray:
        """(len(indices),) bool, within ``radius`` and ``turn`` of any of ``positives``."""
        if len(indices) == 0 or len(positives) == 0:
            return np.zeros(len(indices), bool)
        centers, phis = self.candidates.centers, self.candidates.phis
        offset = centers[indices, None, :2] - centers[None, positives, :2]
        close = np.einsum("ijk,ijk->ij", offset, offset) <= self.radius**2
        turn = np.abs(phis[indices, None] - phis[None, positives]) % np.pi
        turned = np.minimum(turn, np.pi - turn) <= self.turn
        return (close & turned).any(axis=1)


@dataclass(frozen=True)
class EvenFillIn:
    """``budget`` coarse positives spread evenly over position and angle, in one round
    (``diverse_subset``, the half opening as the angle's lever: the distance a finger tip
    moves)."""

    candidates: Candidates
    budget: int
    lever: float
    rng: np.random.Generator

    def next_round(
        self, passed: np.ndarray, prior: np.ndarray, filled: np.ndarray, labels: np.ndarray
    ) -> np.ndarray:
        if len(filled):
            return np.zeros(0, np.int64)
        chosen = diverse_subset(
            self.candidates.centers[passed],
            self.candidates.phis[passed],
            self.budget,
            self.lever,
            self.rng,
        )
        return passed[chosen]
