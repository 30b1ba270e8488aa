"""The grasp trials of a physics world: the approach sweep, then close, lift, hold (and shake).

``GraspTrials`` holds the trial half of ``gmd.workers.physics.PhysicsWorld``, which builds
the world (table, hand, the object and a scene's neighbours) and saves its state; each trial
restores that state, so trials are independent of one another.
"""

from __future__ import annotations

import numpy as np

from gmd.workers.shake import rotation_angle, shake_sequence
from gmd.workers.trials import (
    INVALID_REASONS,
    SHAKE_METRICS,
    TRIAL_METRICS,
    TrialInvalid,
    TrialNoise,
    TrialParams,
)


class GraspTrials:
    """Trials on the loaded object. The world provides ``p`` and ``client`` (PyBullet),
    ``gripper``, the bodies ``hand``, ``fingers``, ``constraint``, ``table``, ``object`` and
    ``neighbours``, and ``state``, ``object_mass``, ``object_top`` and ``_set_pad_friction``
    from loading."""

    def run_trials(
        self,
        centers: np.ndarray,
        phis: np.ndarray,
        params: TrialParams = TrialParams(),
        shake: bool = False,
        noise: TrialNoise | None = None,
    ) -> dict[str, np.ndarray]:
        """The nominal trial for each grasp: approach from above, close, lift, hold (then
        shake).

        Parameters
        ----------
        centers : (n, 3) float64, metres, grasp centres in the world frame
        phis : (n,) float64, radians, grasp axis angle from world +x
        shake : bool, continue each held grasp with the shake and twist sequence
        noise : TrialNoise, perturb pose, pad friction and object mass for this batch

        Returns
        -------
        metrics : dict of (n,) float64, the TRIAL_METRICS (and SHAKE_METRICS with
            ``shake``), plus ``center_shift_aux``: the object-frame distance between the
            grasp centre before closing and the hand after closing,
            ``neighbour_disturbed_aux``: 1 where a neighbour of a scene moved more than
            ``params.neighbour_tolerance`` (a failure), and ``trial_invalid``:
            0 where the trial was data, else why not as 1 + the reason's index in
            ``INVALID_REASONS`` (its outputs null, ``sim_success`` 0; ``TrialCounts``
            counts them)
        """
        if self.object is None:
            raise RuntimeError("load_object must be called before run_trials")
        names = (
            *TRIAL_METRICS,
            *(SHAKE_METRICS if shake else ()),
            "center_shift_aux",
            "neighbour_disturbed_aux",
            "trial_invalid",
        )
        results = {name: np.full(len(centers), np.nan) for name in names}
        noise = noise or TrialNoise()
        centers = np.asarray(centers, dtype=np.float64) + [noise.dx, noise.dy, 0.0]
        phis = np.asarray(phis, dtype=np.float64) + noise.dphi
        self._apply_noise(noise)
        try:
            for i, (center, phi) in enumerate(zip(centers, phis, strict=True)):
                try:
                    outcome = self._trial(center, float(phi), params, shake)
                    outcome["trial_invalid"] = 0.0
                except TrialInvalid as invalid:
                    # Not data: nothing of it is kept, and it never counts as a success.
                    code = float(INVALID_REASONS.index(invalid.reason) + 1)
                    outcome = {"sim_success": 0.0, "approach_collision": 0.0, "trial_invalid": code}
                for name, value in outcome.items():
                    results[name][i] = value
        finally:
            self._apply_noise(TrialNoise())
        return results

    def _apply_noise(self, noise: TrialNoise) -> None:
        # restoreState restores poses and velocities, not dynamics, so these stay until reset.
        p, c = self.p, self.client
        self._set_pad_friction(noise.friction_factor)
        p.changeDynamics(
            self.object, -1, mass=self.object_mass * noise.mass_factor, physicsClientId=c
        )

    def approach_start(self, center: np.ndarray, params: TrialParams) -> float:
        """Height of the hand's base where the approach to ``center`` starts: its finger
        tips ``params.approach_clearance`` above the object's top (never below the pose)."""
        top = self.object_top + params.approach_clearance + self.gripper.tip_depth
        return float(max(center[2], top))

    def hand_touches(self, center: np.ndarray, phi: float, z: float) -> bool:
        """Whether the open hand at ``center``'s x, y, angle ``phi`` and height ``z`` touches
        the object, a neighbour or the table (the hand is left there)."""
        p, c = self.p, self.client
        orientation = p.getQuaternionFromEuler([0, 0, phi])
        p.resetBasePositionAndOrientation(
            self.hand, [center[0], center[1], float(z)], orientation, physicsClientId=c
        )
        for joint in self.fingers:
            p.resetJointState(self.hand, joint, 0.0, physicsClientId=c)
        return any(
            p.getClosestPoints(self.hand, body, 0.0, physicsClientId=c)
            for body in (self.object, self.table, *self.neighbours)
        )

    def approach_touches(self, center: np.ndarray, phi: float, params: TrialParams) -> bool:
        """Sweep the open hand straight down from above the object to the grasp pose.

        The sweep is kinematic: the hand is placed at each step and PyBullet's collision
        detection asked whether a finger or the palm touches the object or the table, so
        nothing is pushed on the way down. Returns True when something was touched.
        """
        start = self.approach_start(center, params)
        steps = max(1, int(np.ceil((start - center[2]) / params.approach_step)))
        return any(
            self.hand_touches(center, phi, z) for z in np.linspace(start, center[2], steps + 1)
        )

    def _neighbour_positions(self) -> np.ndarray:
        """(k, 3) positions of the neighbours' centres of mass now."""
        p, c = self.p, self.client
        positions = [
            p.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in self.neighbours
        ]
        return np.asarray(positions, np.float64).reshape(-1, 3)

    def _step(self, params: TrialParams) -> None:
        """One simulation step; TrialInvalid when the object moves faster than any grasp
        moves it."""
        p, c = self.p, self.client
        p.stepSimulation(physicsClientId=c)
        speed = float(np.linalg.norm(p.getBaseVelocity(self.object, physicsClientId=c)[0]))
        if speed > params.max_object_speed:
            raise TrialInvalid(INVALID_REASONS[1], f"{speed:.1f} m/s")

    def _check(self, params: TrialParams, phase: str) -> None:
        """Raise TrialInvalid when the fingers left their joints' range or sank into the
        object (checked at the end of each phase)."""
        p, c, hand, obj = self.p, self.client, self.hand, self.object
        half = self.gripper.max_opening / 2
        for joint in self.fingers:
            position = p.getJointState(hand, joint, physicsClientId=c)[0]
            if not -params.joint_tolerance <= position <= half + params.joint_tolerance:
                raise TrialInvalid(INVALID_REASONS[0], f"{position:.4f} m after {phase}")
        deepest = min(
            (point[8] for point in p.getContactPoints(hand, obj, physicsClientId=c)), default=0.0
        )
        if deepest < -params.max_penetration:
            raise TrialInvalid(INVALID_REASONS[2], f"{-deepest * 1000:.1f} mm after {phase}")

    def _trial(
        self, center: np.ndarray, phi: float, params: TrialParams, shake: bool
    ) -> dict[str, float]:
        p, c, hand, obj = self.p, self.client, self.hand, self.object
        spec = self.gripper
        p.restoreState(self.state, physicsClientId=c)
        orientation = p.getQuaternionFromEuler([0, 0, phi])
        p.resetBaseVelocity(hand, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for joint in self.fingers:
            p.resetJointState(hand, joint, 0.0, physicsClientId=c)
            p.setJointMotorControl2(
                hand,
                joint,
                p.POSITION_CONTROL,
                targetPosition=0.0,
                force=spec.force_limit * 5,
                physicsClientId=c,
            )
        if self.approach_touches(center, phi, params):
            failed = dict.fromkeys((*TRIAL_METRICS, "center_shift_aux"), np.nan)
            failed.update(sim_success=0.0, approach_collision=1.0)
            if shake:
                failed.update(shake_sequence(self, None, phi, params, held=False))
            return failed

        def move_to(z: float) -> None:
            p.changeConstraint(
                self.constraint,
                [center[0], center[1], z],
                orientation,
                maxForce=1e4,
                physicsClientId=c,
            )

        def step() -> None:
            self._step(params)

        move_to(center[2])
        object_start = p.getBasePositionAndOrientation(obj, physicsClientId=c)
        neighbours_start = self._neighbour_positions()
        # Close under the force limit: velocity control stalls at force_limit on contact.
        for joint in self.fingers:
            p.setJointMotorControl2(
                hand,
                joint,
                p.VELOCITY_CONTROL,
                targetVelocity=params.close_speed,
                force=spec.force_limit,
                physicsClientId=c,
            )
        for _ in range(params.close_steps):
            step()
        self._check(params, "closing")
        object_closed = p.getBasePositionAndOrientation(obj, physicsClientId=c)
        hand_closed = p.getBasePositionAndOrientation(hand, physicsClientId=c)
        closed = [p.getJointState(hand, j, physicsClientId=c)[0] for j in self.fingers]
        final_width = spec.max_opening - sum(closed)
        relative_closed = p.multiplyTransforms(*p.invertTransform(*hand_closed), *object_closed)
        # Lift, then hold still.
        for k in range(1, params.lift_steps + 1):
            move_to(center[2] + params.lift_height * k / params.lift_steps)
            step()
        for _ in range(params.hold_steps):
            step()
        self._check(params, "the hold")
        object_end = p.getBasePositionAndOrientation(obj, physicsClientId=c)
        hand_end = p.getBasePositionAndOrientation(hand, physicsClientId=c)
        relative_end = p.multiplyTransforms(*p.invertTransform(*hand_end), *object_end)

        left = p.getContactPoints(hand, obj, self.fingers[0], -1, physicsClientId=c)
        right = p.getContactPoints(hand, obj, self.fingers[1], -1, physicsClientId=c)
        touching_table = len(p.getContactPoints(obj, self.table, physicsClientId=c)) > 0
        force_left = sum(point[9] for point in left)
        force_right = sum(point[9] for point in right)
        normal_total = force_left + force_right
        tangential = sum(np.hypot(point[10], point[12]) for point in (*left, *right))
        rise = object_end[0][2] - object_start[0][2]
        hand_rise = hand_end[0][2] - hand_closed[0][2]
        lift_ratio = float(rise / hand_rise) if hand_rise > 1e-6 else np.nan
        if lift_ratio > params.max_lift_ratio:
            raise TrialInvalid(INVALID_REASONS[3], f"lift ratio {lift_ratio:.2f}")
        moved = np.linalg.norm(self._neighbour_positions() - neighbours_start, axis=1)
        disturbed = bool(np.any(moved > params.neighbour_tolerance))
        success = (
            rise >= params.success_lift_fraction * params.lift_height
            and len(left) > 0
            and len(right) > 0
            and not touching_table
            and not disturbed
        )
        metrics = {
            "sim_success": float(success),
            "neighbour_disturbed_aux": float(disturbed),
            "lift_ratio": lift_ratio,
            "final_width": float(final_width),
            "close_displacement": float(
                np.linalg.norm(np.subtract(object_closed[0][:2], object_start[0][:2]))
            ),
            "close_rotation": rotation_angle(object_start[1], object_closed[1], p),
            "lift_slip": float(np.linalg.norm(np.subtract(relative_end[0], relative_closed[0]))),
            "lift_rotation": rotation_angle(relative_closed[1], relative_end[1], p),
            "contact_points": float(len(left) + len(right)),
            "normal_force_balance": (
                1.0 - abs(force_left - force_right) / normal_total if normal_total > 0 else np.nan
            ),
            "friction_utilization": (
                tangential / (spec.friction * normal_total) if normal_total > 0 else np.nan
            ),
            "approach_collision": 0.0,
        }
        # Where the grasp centre sat on the object before closing, against where the hand
        # sits on it after closing: the contrastive group's center_shift.
        planned = p.multiplyTransforms(*p.invertTransform(*object_start), center, [0, 0, 0, 1])
        reached = p.multiplyTransforms(*p.invertTransform(*object_closed), *hand_closed)
        metrics["center_shift_aux"] = float(np.linalg.norm(np.subtract(planned[0], reached[0])))
        if shake:
            top = [center[0], center[1], center[2] + params.lift_height]
            metrics.update(shake_sequence(self, top, phi, params, held=success))
        return metrics
