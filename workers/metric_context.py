"""What the metric groups know of one object: its mesh, candidates and physics body, the
parameters they run with, and the object's seeded perturbations for the robust groups.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from gmd.workers.gripper import GripperSpec
from gmd.workers.physics import world_for
from gmd.workers.priori import object_radius, robust_offsets
from gmd.workers.sampling import Candidates
from gmd.workers.trials import TrialCounts, TrialNoise, TrialParams
from gmd.workers.wrench import WrenchParams


@dataclass(frozen=True)
class MetricParams:
    cone_edges: int = 8  # sides of each contact's friction pyramid
    robust_samples: int = 10  # K perturbations for robust_force_closure and robust_epsilon
    robust_trials: int = 5  # N noisy trials for robust_success_rate
    position_sigma: float = 0.0025  # m
    angle_sigma: float = 0.0873  # rad (5 degrees)
    friction_range: tuple[float, float] = (0.7, 1.1)  # factor on the pads' friction
    mass_range: tuple[float, float] = (0.8, 1.25)  # factor on the object's mass
    com_sigma: float = 0.005  # m per axis, the centre of mass's uncertainty (robust_epsilon)

    def wrench(self, gripper: GripperSpec) -> WrenchParams:
        """The wrench space's pyramids with the gripper's soft pads."""
        return WrenchParams(self.cone_edges, gripper.pad_radius)


@dataclass
class ObjectContext:
    """What the group functions need to know about one prepared object.

    Attributes
    ----------
    mesh : trimesh.Trimesh, world frame, on the table
    candidates : Candidates, the object's (centred, merged) grasps
    center_of_mass : (3,) float64, metres; mass : float, kg
    collision_path, body_pose : the physics body (see ``PreparedObject``)
    neighbours : in a scene, the other objects' physics bodies, ``(collision_path, mass,
        body_pose)`` each: the trials run among them (``PhysicsWorld.load_object``)
    obstacles : in a scene, one mesh of the object and its neighbours, what the fingers
        and the palm must clear on the way down (the collision group); else ``mesh``
    trials : TrialCounts, every trial run for this object so far (``run_trials``)
    """

    mesh: object
    candidates: Candidates
    center_of_mass: np.ndarray
    mass: float
    collision_path: str
    body_pose: np.ndarray
    gripper: GripperSpec
    metric_params: MetricParams = field(default_factory=MetricParams)
    trial_params: TrialParams = field(default_factory=TrialParams)
    seed: int = 0
    object_id: str = ""
    neighbours: tuple[tuple[str, float, np.ndarray], ...] = ()
    obstacles: object = None

    def __post_init__(self) -> None:
        self.radius = object_radius(self.mesh, self.center_of_mass)
        self.trials = TrialCounts()
        if self.obstacles is None:
            self.obstacles = self.mesh

    def rng(self, purpose: str) -> np.random.Generator:
        """A generator fixed by the job seed, the object and the purpose, so a group's
        random draws do not depend on which groups ran before it."""
        digest = hashlib.sha256(f"{self.object_id}\0{purpose}".encode()).digest()
        return np.random.default_rng([self.seed, int.from_bytes(digest[:8], "little")])

    def world(self):
        """This process's physics world with this object loaded (reloaded only when another
        object was loaded in between)."""
        world = world_for(self.gripper)
        body = (self.collision_path, self.mass, self.body_pose, self.neighbours)
        if not world.holds(*body):
            world.load_object(*body)
        return world

    def run_trials(self, centers: np.ndarray, phis: np.ndarray, **options) -> dict[str, np.ndarray]:
        """``PhysicsWorld.run_trials`` on this object with its trial parameters, counted
        in ``trials``; ``options`` are its ``shake`` and ``noise``."""
        run = self.world().run_trials(centers, phis, self.trial_params, **options)
        self.trials.add(run)
        return run

    def subset(self, indices: np.ndarray) -> Candidates:
        return Candidates(self.candidates.centers[indices], self.candidates.phis[indices])


@dataclass(frozen=True)
class RobustDraws:
    """The K perturbations of the robust priori group, shared by an object's candidates.

    Attributes
    ----------
    offsets : (k, 3) float64, (dx m, dy m, dphi rad) of the grasp pose
    friction : (k,) float64, factors on the pads' friction
    com : (k, 3) float64, metres, offsets of the centre of mass
    """

    offsets: np.ndarray
    friction: np.ndarray
    com: np.ndarray


def robust_draws(ctx: ObjectContext) -> RobustDraws:
    p = ctx.metric_params
    rng = ctx.rng("robust_priori")
    offsets = robust_offsets(rng, p.robust_samples, p.position_sigma, p.angle_sigma)
    friction = rng.uniform(*p.friction_range, p.robust_samples)
    com = rng.normal(0.0, p.com_sigma, (p.robust_samples, 3))
    return RobustDraws(offsets, friction, com)


def trial_noises(ctx: ObjectContext) -> list[TrialNoise]:
    """The N perturbations of the robust trials, the same for every candidate of an object."""
    p = ctx.metric_params
    rng = ctx.rng("robust_trials")
    offsets = robust_offsets(rng, p.robust_trials, p.position_sigma, p.angle_sigma)
    friction = rng.uniform(*p.friction_range, p.robust_trials)
    mass = rng.uniform(*p.mass_range, p.robust_trials)
    return [
        TrialNoise(float(dx), float(dy), float(dphi), float(f), float(m))
        for (dx, dy, dphi), f, m in zip(offsets, friction, mass, strict=True)
    ]
