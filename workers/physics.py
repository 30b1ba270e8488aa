"""PyBullet world of one worker process: table, parametric gripper, object settling and trials.

One DIRECT client per process, reused for every object; between trials the saved world
state is restored instead of reloading bodies, which keeps trials cheap and independent.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from gmd.schema.metrics import METRIC_GROUPS
from gmd.workers.gripper import GripperSpec, gripper_urdf

TIME_STEP = 1.0 / 240.0


@dataclass(frozen=True)
class TrialParams:
    approach_height: float = 0.04  # m the open gripper descends onto the grasp pose
    lift_height: float = 0.10  # m
    close_speed: float = 0.15  # m/s per finger
    descend_steps: int = 24
    close_steps: int = 72
    lift_steps: int = 96
    hold_steps: int = 48
    success_lift_fraction: float = 0.7  # the object must rise this share of the lift


TRIAL_METRICS = METRIC_GROUPS["trial"]


def _import_pybullet():
    try:
        import pybullet
    except ImportError as error:  # pragma: no cover - pybullet is a core dependency
        raise ImportError("the physics trials need the 'pybullet' package") from error
    return pybullet


def _rotation_angle(quat_a, quat_b, p) -> float:
    """Angle of the rotation between two orientations, radians."""
    diff = p.getDifferenceQuaternion(quat_a, quat_b)
    w = min(1.0, abs(diff[3]))
    return float(2.0 * np.arccos(w))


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
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(TIME_STEP, physicsClientId=self.client)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self.client)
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
        for link in (-1, *self.fingers):
            # PyBullet multiplies the two bodies' coefficients: the object gets 1.0, so the
            # pads' coefficient is the gripper's friction against any object.
            p.changeDynamics(
                self.hand, link, lateralFriction=gripper.friction, physicsClientId=self.client
            )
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
        self.object: int | None = None
        self.state: int | None = None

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
        self.remove_object()
        self._park_hand()
        body = self._create_body(collision_path, mass, pose)
        p, c = self.p, self.client
        for _ in range(int(seconds / TIME_STEP)):
            p.stepSimulation(physicsClientId=c)
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=c)
        p.removeBody(body, physicsClientId=c)
        return _pybullet_to_pose(position, orientation)

    def load_object(self, collision_path: str, mass: float, pose: np.ndarray):
        """Place the object at ``pose`` (its collision frame) and save the state for trials."""
        self.remove_object()
        self._park_hand()
        self.object = self._create_body(collision_path, mass, pose)
        self.state = self.p.saveState(physicsClientId=self.client)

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
        self, centers: np.ndarray, phis: np.ndarray, params: TrialParams = TrialParams()
    ) -> dict[str, np.ndarray]:
        """The nominal trial for each grasp: descend open, close, lift, hold.

        Parameters
        ----------
        centers : (n, 3) float64, metres, grasp centres in the world frame
        phis : (n,) float64, radians, grasp axis angle from world +x

        Returns
        -------
        metrics : dict of (n,) float64 arrays, one per name in TRIAL_METRICS
        """
        if self.object is None:
            raise RuntimeError("load_object must be called before run_trials")
        results = {name: np.full(len(centers), np.nan) for name in TRIAL_METRICS}
        for i, (center, phi) in enumerate(zip(np.asarray(centers), np.asarray(phis), strict=True)):
            for name, value in self._trial(center, float(phi), params).items():
                results[name][i] = value
        return results

    def _trial(self, center: np.ndarray, phi: float, params: TrialParams) -> dict[str, float]:
        p, c, hand, obj = self.p, self.client, self.hand, self.object
        spec = self.gripper
        p.restoreState(self.state, physicsClientId=c)
        orientation = p.getQuaternionFromEuler([0, 0, phi])
        start = [center[0], center[1], center[2] + params.approach_height]
        p.resetBasePositionAndOrientation(hand, start, orientation, physicsClientId=c)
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
        table_force = 0.0

        def move_to(z: float) -> None:
            p.changeConstraint(
                self.constraint,
                [center[0], center[1], z],
                orientation,
                maxForce=1e4,
                physicsClientId=c,
            )

        def step() -> None:
            p.stepSimulation(physicsClientId=c)

        # Descend open onto the grasp pose.
        for k in range(1, params.descend_steps + 1):
            move_to(center[2] + params.approach_height * (1 - k / params.descend_steps))
            step()
            table_force = max(table_force, self._contact_force(hand, self.table))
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
            table_force = max(table_force, self._contact_force(hand, self.table))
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
        success = (
            rise >= params.success_lift_fraction * params.lift_height
            and len(left) > 0
            and len(right) > 0
            and not touching_table
        )
        return {
            "sim_success": float(success),
            "lift_ratio": float(rise / hand_rise) if hand_rise > 1e-6 else np.nan,
            "final_width": float(final_width),
            "close_displacement": float(
                np.linalg.norm(np.subtract(object_closed[0][:2], object_start[0][:2]))
            ),
            "close_rotation": _rotation_angle(object_start[1], object_closed[1], p),
            "lift_slip": float(np.linalg.norm(np.subtract(relative_end[0], relative_closed[0]))),
            "lift_rotation": _rotation_angle(relative_closed[1], relative_end[1], p),
            "contact_points": float(len(left) + len(right)),
            "normal_force_balance": (
                1.0 - abs(force_left - force_right) / normal_total if normal_total > 0 else np.nan
            ),
            "friction_utilization": (
                tangential / (spec.friction * normal_total) if normal_total > 0 else np.nan
            ),
            "table_contact_force": float(table_force),
        }

    def _contact_force(self, body_a: int, body_b: int) -> float:
        points = self.p.getContactPoints(body_a, body_b, physicsClientId=self.client)
        return float(sum(point[9] for point in points))


def _pose_to_pybullet(pose: np.ndarray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    return list(pose[:3, 3]), list(Rotation.from_matrix(pose[:3, :3]).as_quat())


def _pybullet_to_pose(position, orientation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(orientation).as_matrix()
    pose[:3, 3] = position
    return pose


_WORLDS: dict[GripperSpec, PhysicsWorld] = {}


def world_for(gripper: GripperSpec) -> PhysicsWorld:
    """This process's physics world for a gripper, created on first use."""
    world = _WORLDS.get(gripper)
    if world is None:
        for other in _WORLDS.values():
            other.close()
        _WORLDS.clear()
        world = _WORLDS[gripper] = PhysicsWorld(gripper)
    return world
