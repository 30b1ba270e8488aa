"""PyBullet world of one worker process: table, parametric gripper, objects and settling.

One DIRECT client per process, reused for every object; between trials the saved world
state is restored instead of reloading bodies, which keeps trials cheap and independent.
The trials themselves are ``gmd.workers.grasp_trials``; what a trial takes and gives is in
``gmd.workers.trials``, its shake in ``gmd.workers.shake``.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from gmd.workers.grasp_trials import GraspTrials
from gmd.workers.gripper import GripperSpec, gripper_urdf
from gmd.workers.trials import TIME_STEP


def _import_pybullet():
    try:
        import pybullet
    except ImportError as error:  # pragma: no cover - pybullet is a core dependency
        raise ImportError("the physics trials need the 'pybullet' package") from error
    return pybullet


class PhysicsWorld(GraspTrials):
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
        self.neighbours: list[int] = []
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
            for body in (self.object, *self.neighbours):
                self.p.removeBody(body, physicsClientId=self.client)
            self.object, self.neighbours = None, []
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

    def settle_together(
        self,
        bodies: list[tuple[str, float, np.ndarray]],
        seconds: float,
        rest_speed: float,
        max_seconds: float,
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """Drop several objects at once (a scene) and return where they came to rest.

        ``bodies`` are ``settle``'s arguments, one triple per object, created in order in a
        world built afresh, so the same bodies settle the same way. After ``seconds`` the
        simulation goes on, a quarter second at a time, until every object is slower than
        ``rest_speed`` (m/s) or ``max_seconds`` have passed. Returns the resting poses and
        the final speeds. A little rolling friction stops a cylinder on its side, which
        PyBullet would otherwise roll on forever.
        """
        self._fresh_world()
        p, c = self.p, self.client
        ids = [self._create_body(path, mass, pose) for path, mass, pose in bodies]
        for body in ids:
            p.changeDynamics(body, -1, rollingFriction=0.01, physicsClientId=c)
        steps, quarter = int(seconds / TIME_STEP), int(0.25 / TIME_STEP)
        speeds = np.full(len(ids), np.inf)
        while steps <= max_seconds / TIME_STEP and not (speeds < rest_speed).all():
            for _ in range(steps if np.isinf(speeds).all() else quarter):
                p.stepSimulation(physicsClientId=c)
            steps += quarter
            speeds = np.array(
                [np.linalg.norm(p.getBaseVelocity(b, physicsClientId=c)[0]) for b in ids]
            )
        rest = [
            _pybullet_to_pose(*p.getBasePositionAndOrientation(b, physicsClientId=c)) for b in ids
        ]
        self._fresh_world()
        return rest, speeds

    def load_object(
        self,
        collision_path: str,
        mass: float,
        pose: np.ndarray,
        neighbours: tuple[tuple[str, float, np.ndarray], ...] = (),
    ):
        """Place the object at ``pose`` (its collision frame), and in a scene its
        ``neighbours`` (``settle``'s triples) where they lie, and save the state for trials.
        Neighbours are free bodies: a grasp can drag or lift them."""
        self._fresh_world()
        p, c = self.p, self.client
        self.object = self._create_body(collision_path, mass, pose)
        self.neighbours = [self._create_body(*neighbour) for neighbour in neighbours]
        self.object_mass = mass
        # The approach starts above the highest point of every collision shape: in a
        # scene the hand comes down from above all of it.
        self.object_top = max(
            float(p.getAABB(body, physicsClientId=c)[1][2])
            for body in (self.object, *self.neighbours)
        )
        self.loaded = _world_key(collision_path, mass, pose, neighbours)
        self.state = p.saveState(physicsClientId=c)

    def _fresh_world(self) -> None:
        self.object = self.state = None  # resetSimulation drops bodies and saved states
        self._build()

    def holds(
        self,
        collision_path: str,
        mass: float,
        pose: np.ndarray,
        neighbours: tuple[tuple[str, float, np.ndarray], ...] = (),
    ) -> bool:
        """Whether ``load_object`` was last called with these arguments."""
        key = _world_key(collision_path, mass, pose, neighbours)
        return self.object is not None and self.loaded == key

    def _park_hand(self) -> None:
        p, c = self.p, self.client
        p.resetBasePositionAndOrientation(self.hand, [0, 0, 2], [0, 0, 0, 1], physicsClientId=c)
        p.changeConstraint(
            self.constraint, [0, 0, 2], [0, 0, 0, 1], maxForce=1e4, physicsClientId=c
        )
        for joint in self.fingers:
            p.resetJointState(self.hand, joint, 0.0, physicsClientId=c)


def _world_key(collision_path, mass, pose, neighbours) -> tuple:
    """What a loaded world holds, comparable: the object and its neighbours, exactly."""
    bodies = ((collision_path, mass, pose), *neighbours)
    return tuple((path, m, np.asarray(q, np.float64).tobytes()) for path, m, q in bodies)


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
