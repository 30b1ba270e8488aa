"""What a PyBullet trial is given and gives back: its parameters and noise, the metrics it
reports, why a trial is not data, and the count of trials run and found invalid.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from gmd.schema.metrics import METRIC_GROUPS

TIME_STEP = 1.0 / 240.0  # s, PyBullet's step, for settling, the trials and the shake


@dataclass(frozen=True)
class TrialParams:
    # The approach: the open hand starts with its finger tips this far above the object's
    # top and is swept straight down to the grasp pose in steps of at most approach_step;
    # touching the object or the table on the way ends the trial (approach_collision).
    approach_clearance: float = 0.02  # m
    approach_step: float = 0.004  # m, below the finger thickness
    lift_height: float = 0.10  # m
    close_speed: float = 0.15  # m/s per finger
    close_steps: int = 72
    lift_steps: int = 96
    hold_steps: int = 48
    success_lift_fraction: float = 0.7  # the object must rise this share of the lift
    shake_amplitudes: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04)  # m, one level each
    shake_frequency: float = 5.0  # Hz; 1 cm at 5 Hz peaks at 1 g, 4 cm at 4 g
    twist_angle: float = 0.5236  # rad (30 degrees), one way and back
    twist_steps: int = 24  # each way
    held_slip: float = 0.01  # m the object may move in the hand and still count as held
    # In a scene: a neighbour that moved this far between the approach and the end of the
    # hold was dragged or lifted with the object, and the trial is a failure.
    neighbour_tolerance: float = 0.02  # m
    # States no rigid grasp produces: beyond them a trial is invalid, never a success.
    joint_tolerance: float = 0.002  # m a finger may stand beyond its joint's range
    max_object_speed: float = 3.0  # m/s; the hand's fastest shake moves at 1.3 m/s
    max_penetration: float = 0.005  # m of finger in the object
    max_lift_ratio: float = 1.2  # object rise over hand rise


@dataclass(frozen=True)
class TrialNoise:
    """One noisy trial's perturbation, applied to every grasp of a robust batch."""

    dx: float = 0.0  # m
    dy: float = 0.0  # m
    dphi: float = 0.0  # rad
    friction_factor: float = 1.0
    mass_factor: float = 1.0


TRIAL_METRICS = METRIC_GROUPS["trial"]
SHAKE_METRICS = METRIC_GROUPS["shake"]
# Why a trial was not data (``TrialInvalid.reason``), in the order the checks run.
INVALID_REASONS = (
    "finger beyond its joint range",
    "object speed",
    "finger penetration",
    "object rose more than the hand",
)


@dataclass
class TrialCounts:
    """Trials run, and those that were not data by reason (``INVALID_REASONS``).

    Attributes
    ----------
    trials : int
    invalid : Counter reason -> trials
    """

    trials: int = 0
    invalid: Counter[str] = field(default_factory=Counter)

    def add(self, run: dict[str, np.ndarray]) -> None:
        """Count a batch of ``PhysicsWorld.run_trials``, from its ``trial_invalid`` codes."""
        codes = np.asarray(run["trial_invalid"], np.int64)
        self.trials += len(codes)
        for code in codes[codes > 0]:
            self.invalid[INVALID_REASONS[code - 1]] += 1

    def merge(self, other: TrialCounts) -> None:
        """Add another object's counts (a scene's objects, summed)."""
        self.trials += other.trials
        self.invalid.update(other.invalid)

    @property
    def n_invalid(self) -> int:
        return sum(self.invalid.values())

    def by_reason(self) -> dict[str, int]:
        """Invalid trials by reason, in the order the checks run; reasons with none left out."""
        return {reason: self.invalid[reason] for reason in INVALID_REASONS if self.invalid[reason]}


class TrialInvalid(Exception):
    """A trial reached a state no rigid grasp produces; ``reason`` is one of
    ``INVALID_REASONS``."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
