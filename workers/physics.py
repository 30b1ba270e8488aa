"""PyBullet world of one worker process: table, parametric gripper, object settling and trials.

One DIRECT client per process, reused for every object; between trials the saved world
state is restored instead of reloading bodies, which keeps trials cheap and independent.
What a trial takes and gives is in ``gmd.workers.trials``, its shake in ``gmd.workers.shake``.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from gmd.workers.gripper import GripperSpec, gripper_urdf
from gmd.workers.shake import rotation_angle, shake_sequence
from gmd.workers.trials import (
    INVALID_REASONS,
    SHAKE_METRICS,
    TIME_STEP,
    TRIAL_METRICS,
    TrialInvalid,
    TrialNoise,
    TrialParams,
)


def _import_pybullet():
    try:
        import pybullet
    except ImportError as error:  # pragma: no cover - pybullet is a core dependency
        raise ImportError("the physics trials need the 'pybullet' package") from error
    return pybullet


class PhysicsWorld:
    """A PyBullet DIRECT client holding the table and one gripper.

    Parameters
    ----------
    gripper : GripperSpec
    """

    def __init__(self, gripper: GripperSpec):
        p = _import_pybullet()
        self.p = p
        self.gripper = gripper
        self.client = p.connect(p.DIRECT)
        self._build()

    def _build(self) -> None:
        """An empty world with the table and the hand, the same whatever ran before.

        PyBullet's outcomes depend on body ids and on what the world held before (the
        order of contact pairs, cached contacts), so every object starts from a world built
        afresh: a shard retried in another worker gives the same grasps.
        """
        p, gripper = self.p, self.gripper
        p.resetSimulation(physicsClientId=self.client)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(TIME_STEP, physicsClientId=self.client)
        # contactERP 0.5 (Bullet's default 0.2): a finger squeezing a light object at the force
        # limit otherwise sinks 4-7 mm into it, and 4 % of trials on the demo objects were
        # invalid; 0.5 removes it at no extra cost, where more solver iterations cost 40 %.
        p.setPhysicsEngineParameter(
            deterministicOverlappingPairs=1, contactERP=0.5, physicsClientId=self.client
        )
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.client)
        self.table = p.createMultiBody(0, plane, physicsClientId=self.client)
        p.changeDynamics(self.table, -1, lateralFriction=0.5, physicsClientId=self.client)
        with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as handle:
            handle.write(gripper_urdf(gripper))
        try:
            self.hand = p.loadURDF(
                handle.name, [0, 0, 2], useFixedBase=False, physicsClientId=self.client
            )
        finally:
            os.unlink(handle.name)
        self.fingers = (0, 1)
        self._set_pad_friction(1.0)
        self.constraint = p.createConstraint(
            self.hand,
            -1,
            -1,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            [0, 0, 2],
            physicsClientId=self.client,
        )
        # Parallel-jaw fingers move together (a rack or a linkage): without this gear two
        # saturated motors leave the object free to slide along the closing axis.
        self.gear = p.createConstraint(
            self.hand,
            self.fingers[0],
            self.hand,
            self.fingers[1],
            p.JOINT_GEAR,
            [1, 0, 0],
            [0, 0, 0],
            [0, 0, 0],
            physicsClientId=self.client,
        )
        p.changeConstraint(
            self.gear, gearRatio=-1, maxForce=1e4, erp=0.8, physicsClientId=self.client
        )
        self.object: int | None = None
        self.state: int | None = None

    def _set_pad_friction(self, factor: float) -> None:
        # Bullet multiplies the bodies' lateral coefficients and combines spinning friction
        # as spinning_a * lateral_b + spinning_b * lateral_a: the object gets lateral 1.0
        # and spinning 0, so against any object the pads have the gripper's friction and the
        # soft-finger torsional limit friction * pad_radius * f_n that the wrench space uses.
        friction = self.gripper.friction * factor
        for link in (-1, *self.fingers):
            self.p.changeDynamics(
                self.hand,
                link,
                lateralFriction=friction,
                spinningFriction=friction * self.gripper.pad_radius,
                physicsClientId=self.client,
            )

    def close(self) -> None:
        if self.p.isConnected(self.client):
            self.p.disconnect(self.client)

    # -- objects ---------------------------------------------------------------------------

    def _create_body(self, collision_path: str, mass: float, pose: np.ndarray):
        # The collision file is centred on the centre of mass, so the frame PyBullet reports
        # for the body (its inertial frame) is the frame of the file.
        p, c = self.p, self.client
        shape = p.createCollisionShape(p.GEOM_MESH, fileName=collision_path, physicsClientId=c)
        if shape < 0:
            raise RuntimeError(f"PyBullet could not load the collision mesh {collision_path}")
        position, orientation = _pose_to_pybullet(pose)
        body = p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=shape,
            basePosition=position,
            baseOrientation=orientation,
            baseInertialFramePosition=[0, 0, 0],
            physicsClientId=c,
        )
        p.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=c)
        return body

    def remove_object(self) -> None:
        if self.object is not None:
            self.p.removeBody(self.object, physicsClientId=self.client)
            self.object = None
        if self.state is not None:
            self.p.removeState(self.state, physicsClientId=self.client)
            self.state = None

    def settle(
        self, collision_path: str, mass: float, pose: np.ndarray, seconds: float = 1.5
    ) -> np.ndarray:
        """Drop the object from ``pose`` onto the table and return its resting pose.

        Parameters
        ----------
        collision_path : str, OBJ of convex parts, centred on the centre of mass
        mass : float, kg
        pose : (4, 4) float64, start pose of the collision file's frame in the world

        Returns
        -------
        rest : (4, 4) float64, pose of the same frame after settling
        """
        self._fresh_world()
        body = self._create_body(collision_path, mass, pose)
        p, c = self.p, self.client
        for _ in range(int(seconds / TIME_STEP)):
            p.stepSimulation(physicsClientId=c)
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=c)
        p.removeBody(body, physicsClientId=c)
        return _pybullet_to_pose(position, orientation)

    def load_object(self, collision_path: str, mass: float, pose: np.ndarray):
        """Place the object at ``pose`` (its collision frame) and save the state for trials."""
        self._fresh_world()
        self.object = self._create_body(collision_path, mass, pose)
        self.object_mass = mass
        # The approach starts above the highest point of the collision shape.
        self.object_top = float(self.p.getAABB(self.object, physicsClientId=self.client)[1][2])
        self.loaded = (collision_path, mass, np.asarray(pose, np.float64).tobytes())
        self.state = self.p.saveState(physicsClientId=self.client)

    def _fresh_world(self) -> None:
        self.object = self.state = None  # resetSimulation drops bodies and saved states
        self._build()

    def holds(self, collision_path: str, mass: float, pose: np.ndarray) -> bool:
        """Whether ``load_object`` was last called with these arguments."""
        key = (collision_path, mass, np.asarray(pose, np.float64).tobytes())
        return self.object is not None and self.loaded == key

    def _park_hand(self) -> None:
        p, c = self.p, self.client
        p.resetBasePositionAndOrientation(self.hand, [0, 0, 2], [0, 0, 0, 1], physicsClientId=c)
        p.changeConstraint(
            self.constraint, [0, 0, 2], [0, 0, 0, 1], maxForce=1e4, physicsClientId=c
        )
        for joint in self.fingers:
            p.resetJointState(self.hand, joint, 0.0, physicsClientId=c)

    # -- trials ----------------------------------------------------------------------------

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
            grasp centre before closing and the hand after closing, and ``trial_invalid``:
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
        the object or the table (the hand is left there)."""
        p, c = self.p, self.client
        orientation = p.getQuaternionFromEuler([0, 0, phi])
        p.resetBasePositionAndOrientation(
            self.hand, [center[0], center[1], float(z)], orientation, physicsClientId=c
        )
        for joint in self.fingers:
            p.resetJointState(self.hand, joint, 0.0, physicsClientId=c)
        return any(
            p.getClosestPoints(self.hand, body, 0.0, physicsClientId=c)
            for body in (self.object, self.table)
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
        success = (
            rise >= params.success_lift_fraction * params.lift_height
            and len(left) > 0
            and len(right) > 0
            and not touching_table
        )
        metrics = {
            "sim_success": float(success),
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


def _pose_to_pybullet(pose: np.ndarray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    return list(pose[:3, 3]), list(Rotation.from_matrix(pose[:3, :3]).as_quat())


def _pybullet_to_pose(position, orientation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(orientation).as_matrix()
    pose[:3, 3] = position
    return pose


# One world at a time, by hand rather than functools' caches: a world left behind must be
# disconnected, or its PyBullet client lives on with the process.
_WORLDS: dict[GripperSpec, PhysicsWorld] = {}


def world_for(gripper: GripperSpec) -> PhysicsWorld:
    """This process's physics world for a gripper, created on first use."""
    world = _WORLDS.get(gripper)
    if world is None:
        discard_worlds()
        world = _WORLDS[gripper] = PhysicsWorld(gripper)
    return world


def discard_worlds() -> None:
    """Close this process's physics worlds; the next ``world_for`` starts a fresh one.

    After an object fails mid-way (a time limit's signal can strike inside a trial or a
    load), its world may hold a half-loaded object or a stale saved state.
    """
    for world in _WORLDS.values():
        world.close()
    _WORLDS.clear()
