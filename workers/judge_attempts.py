"""The judge's grasp attempts in MuJoCo: one attempt under its execution noise, the success
rate over many noisy attempts, and the labels drawn from the rates.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gmd.workers.gripper import GripperSpec
from gmd.workers.judge import GRAVITY, JudgeObject, JudgeParams, convex_parts, judge_mjcf

# Why an attempt failed, in the order the attempt can fail; "held" is a success.
# "neighbour": in a scene, a neighbour was dragged or lifted with the object.
OUTCOMES = ("approach", "closing", "lift", "neighbour", "tug", "shake", "unstable", "held")


@dataclass(frozen=True)
class AttemptNoise:
    """One attempt's execution error."""

    dx: float = 0.0  # m
    dy: float = 0.0  # m
    dz: float = 0.0  # m
    dphi: float = 0.0  # rad
    friction_factor: float = 1.0
    mass_factor: float = 1.0
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m

    @classmethod
    def draw(cls, params: JudgeParams, rng: np.random.Generator) -> AttemptNoise:
        dx, dy = rng.normal(0.0, params.position_noise, 2)
        return cls(
            dx=float(dx),
            dy=float(dy),
            dz=float(rng.normal(0.0, params.height_noise)),
            dphi=float(rng.normal(0.0, params.angle_noise)),
            friction_factor=float(
                rng.uniform(1 - params.friction_spread, 1 + params.friction_spread)
            ),
            mass_factor=float(rng.uniform(1 - params.mass_spread, 1 + params.mass_spread)),
            com_offset=tuple(float(v) for v in rng.normal(0.0, params.com_noise, 3)),
        )


class Judge:
    """One object in MuJoCo with the gripper, in a scene among its neighbours;
    ``attempt`` runs one grasp attempt.

    Parameters
    ----------
    obj : the prepared object, where it lies
    gripper : the gripper whose grasps are judged
    params : the attempt, the noise and the label rule
    cache_dir : cache root for the convex decomposition (none: not cached)
    neighbours : in a scene, each other object as prepared (resting alone at the table
        centre) and the transform to where it lies; their decompositions are made once, as
        prepared, and moved
    transform : where ``obj``, given as prepared, lies (none: ``obj`` lies as given); its
        decomposition too is then made as prepared and moved, so one cached decomposition
        serves every scene the object is in
    """

    def __init__(
        self,
        obj: JudgeObject,
        gripper: GripperSpec,
        params: JudgeParams = JudgeParams(),
        cache_dir: Path | None = None,
        neighbours: list[tuple[JudgeObject, np.ndarray]] = (),
        transform: np.ndarray | None = None,
    ):
        import mujoco

        self._mj = mujoco
        self.parts = convex_parts(obj, params, cache_dir)
        if transform is not None:
            obj, self.parts = obj.moved(transform), _moved_parts(self.parts, transform)
        self.obj, self.gripper, self.params = obj, gripper, params
        placed = [
            (_moved_parts(convex_parts(o, params, cache_dir), t), o.moved(t)) for o, t in neighbours
        ]
        mjcf = judge_mjcf(self.parts, obj, gripper, params, placed)
        self.model = mujoco.MjModel.from_xml_string(mjcf)
        # A diverging step must end the attempt as "unstable", not silently reset the world.
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        self.data = mujoco.MjData(self.model)
        model = self.model
        self._object = model.body("object").id
        self._object_geoms = np.array(
            [model.geom(f"object{i}").id for i in range(len(self.parts))], np.int64
        )
        self._fingers = np.array(
            [model.geom("finger_left").id, model.geom("finger_right").id], np.int64
        )
        self._hand_geoms = np.array([model.geom("palm").id, *self._fingers], np.int64)
        self._table = model.geom("table").id
        self._neighbours = [model.body(f"neighbour{j}").id for j in range(len(placed))]
        self._neighbour_geoms = np.array(
            [g for g in range(model.ngeom) if model.geom_bodyid[g] in self._neighbours], np.int64
        )
        self._membership: dict[bytes, np.ndarray] = {}
        self._nominal = {
            "mass": float(model.body_mass[self._object]),
            "inertia": model.body_inertia[self._object].copy(),
            "ipos": model.body_ipos[self._object].copy(),
            "friction": model.geom_friction[self._fingers].copy(),
        }
        # The approach starts above everything: the object and every neighbour.
        self.top = max(float(o.vertices[:, 2].max()) for o in [obj, *(o for _, o in placed)])
        self._rest = self._settle()
        # How far the object's centre of mass moved while the world settled: ~0 alone; in a
        # scene the poses PyBullet settled need not rest in MuJoCo, and the grasp then
        # meets an object that moved.
        self.settle_shift = float(np.linalg.norm(self.data.xipos[self._object] - obj.com))

    # -- state ----------------------------------------------------------------------------

    def _settle(self) -> np.ndarray:
        """Every free joint's position (the object's, its neighbours') after resting on the
        table with the hand away."""
        mj, data = self._mj, self.data
        mj.mj_resetData(self.model, data)
        self._park_hand()
        mj.mj_forward(self.model, data)
        mj.mj_step(self.model, data, nstep=int(0.2 / self.params.timestep))
        return data.qpos.copy()

    def _neighbours_moved(self) -> bool:
        """Whether a neighbour's centre of mass moved more than the tolerance from rest."""
        if not self._neighbours:
            return False
        now = self.data.xipos[self._neighbours]
        return bool(
            np.any(
                np.linalg.norm(now - self._neighbours_at_rest, axis=1)
                > self.params.neighbour_tolerance
            )
        )

    def _park_hand(self) -> None:
        high = self.top + 0.5
        self.data.qpos[7:11] = (0.0, 0.0, high, 0.0)
        self.data.ctrl[:4] = (0.0, 0.0, high, 0.0)
        self.data.ctrl[4:6] = -self.params.open_force

    def _apply_noise(self, noise: AttemptNoise) -> None:
        model, nominal = self.model, self._nominal
        model.body_mass[self._object] = nominal["mass"] * noise.mass_factor
        model.body_inertia[self._object] = nominal["inertia"] * noise.mass_factor
        model.body_ipos[self._object] = nominal["ipos"] + np.asarray(noise.com_offset)
        model.geom_friction[self._fingers] = nominal["friction"]
        model.geom_friction[self._fingers, :2] *= noise.friction_factor

    def _touching(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
        n = self.data.ncon
        if n == 0:
            return False
        contact = self.data.contact
        in_a, in_b = self._members(geoms_a), self._members(geoms_b)
        g1, g2 = contact.geom1[:n], contact.geom2[:n]
        return bool(np.any((in_a[g1] & in_b[g2]) | (in_a[g2] & in_b[g1])))

    def _members(self, geoms: np.ndarray) -> np.ndarray:
        """(ngeom,) bool, True for ``geoms``, cached (a lookup beats np.isin every step)."""
        key = geoms.tobytes()
        found = self._membership.get(key)
        if found is None:
            found = np.zeros(self.model.ngeom, bool)
            found[geoms] = True
            self._membership[key] = found
        return found

    def _both_fingers_touch(self) -> bool:
        return all(self._touching(self._fingers[i : i + 1], self._object_geoms) for i in (0, 1))

    def _object_in_hand(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's position and rotation in the hand's frame."""
        data = self.data
        hand = self.model.body("hand").id
        rotation = data.xmat[hand].reshape(3, 3)
        position = rotation.T @ (data.xipos[self._object] - data.xpos[hand])
        return position, rotation.T @ data.ximat[self._object].reshape(3, 3)

    # -- one attempt ----------------------------------------------------------------------

    def attempt(self, grasp, noise: AttemptNoise = AttemptNoise()) -> str:
        """Run one attempt of ``grasp`` = (x, y, z, phi) (grasp centre in metres, z the grasp
        plane's height, phi the closing axis in radians) under ``noise``.

        Returns
        -------
        outcome : one of OUTCOMES: "held", or the phase in which it failed
        """
        mj, model, data, p = self._mj, self.model, self.data, self.params
        x, y, z, phi = (float(v) for v in grasp)
        x, y, z, phi = x + noise.dx, y + noise.dy, z + noise.dz, phi + noise.dphi
        self._apply_noise(noise)
        mj.mj_resetData(model, data)
        data.qpos[:] = self._rest
        # The tips start approach_clearance above the object's top (and its neighbours').
        start = self.top + p.approach_clearance + self.gripper.tip_depth
        data.qpos[7:11] = (x, y, start, phi)
        data.ctrl[:4] = (x, y, start, phi)
        data.ctrl[4:6] = -p.open_force
        mj.mj_forward(model, data)
        self._neighbours_at_rest = data.xipos[self._neighbours].copy()
        weight = self._nominal["mass"] * noise.mass_factor * GRAVITY
        try:
            if not self._approach(start, z):
                return "approach"
            if not self._close():
                return "closing"
            rest_z = data.xipos[self._object, 2]
            grip_position, grip_rotation = self._object_in_hand()

            def held() -> bool:
                position, rotation = self._object_in_hand()
                cos_tilt = (np.trace(grip_rotation.T @ rotation) - 1) / 2
                return bool(
                    data.xipos[self._object, 2] - rest_z >= p.held_lift_fraction * p.lift_height
                    and self._both_fingers_touch()
                    and np.linalg.norm(position - grip_position) <= p.held_slip
                    and np.arccos(np.clip(cos_tilt, -1.0, 1.0)) <= p.held_tilt
                )

            self._move(2, z, z + p.lift_height, p.lift_time)
            self._run(p.hold_time)
            if not held():
                return "lift"
            if self._neighbours_moved():
                return "neighbour"
            for direction in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, -1)):
                data.xfrc_applied[self._object, :3] = p.tug_fraction * weight * np.array(direction)
                self._run(p.tug_time)
            data.xfrc_applied[self._object] = 0.0
            self._run(0.1)
            if not held():
                return "tug"
            lifted = data.ctrl[:2].copy()
            axis = np.array([np.cos(phi), np.sin(phi)])
            for direction in (axis, np.array([-axis[1], axis[0]])):
                self._shake(lifted, direction)
            self._run(0.1)
            return "held" if held() else "shake"
        except FloatingPointError:
            return "unstable"
        finally:
            data.xfrc_applied[:] = 0.0

    def _steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.params.timestep)))

    def _step(self, n: int = 1) -> None:
        self._mj.mj_step(self.model, self.data, nstep=n)
        if not np.isfinite(self.data.qpos).all():
            raise FloatingPointError("the simulation diverged")

    def _run(self, seconds: float) -> None:
        self._step(self._steps(seconds))

    def _move(self, joint: int, start: float, end: float, seconds: float) -> None:
        """Drive one hand joint from ``start`` to ``end`` along a smooth step."""
        n = self._steps(seconds)
        for i in range(1, n + 1):
            s = i / n
            self.data.ctrl[joint] = start + (end - start) * (3 * s * s - 2 * s * s * s)
            self._step()

    def _approach(self, start: float, z: float) -> bool:
        """Lower the open hand from ``start`` to ``z``; False when it touches the object, a
        neighbour or the table on the way (then the grasp lands on something or cannot be
        reached)."""
        n = self._steps(max(start - z, 0.0) / self.params.approach_speed)
        settle = self._steps(0.05)
        obstacles = np.r_[self._object_geoms, self._neighbour_geoms, self._table]
        for i in range(1, n + settle + 1):
            self.data.ctrl[2] = start + (z - start) * min(i / n, 1.0)
            self._step()
            if self._touching(self._hand_geoms, obstacles):
                return False
        return True

    def _close(self) -> bool:
        """Close both fingers under the force limit until they stop (at most the time a
        finger needs to cross the whole opening); True when both then touch the object."""
        p, data = self.params, self.data
        data.ctrl[4:6] = self.gripper.force_limit
        longest = self.gripper.max_opening / 2 / p.close_speed + 0.1
        chunk = self._steps(0.01)
        for _ in range(int(np.ceil(longest / (chunk * p.timestep)))):
            self._step(chunk)
            if np.all(np.abs(data.qvel[10:12]) < 0.1 * p.close_speed):
                break
        self._run(p.grip_time)
        return self._both_fingers_touch()

    def _shake(self, centre: np.ndarray, direction: np.ndarray) -> None:
        p = self.params
        n = self._steps(1.0 / p.shake_frequency)
        for i in range(1, n + 1):
            offset = p.shake_amplitude * np.sin(2 * np.pi * i / n)
            self.data.ctrl[:2] = centre + offset * direction
            self._step()
        self.data.ctrl[:2] = centre

    # -- many attempts --------------------------------------------------------------------

    def success_rate(
        self, grasp, rng: np.random.Generator, attempts: int | None = None
    ) -> tuple[float, Counter]:
        """Share of ``attempts`` (default ``params.attempts``) noisy attempts that held, and
        the count of each outcome."""
        attempts = self.params.attempts if attempts is None else attempts
        outcomes = Counter(
            self.attempt(grasp, AttemptNoise.draw(self.params, rng)) for _ in range(attempts)
        )
        return outcomes["held"] / attempts, outcomes


def _moved_parts(parts: list[np.ndarray], transform: np.ndarray) -> list[np.ndarray]:
    return [p @ transform[:3, :3].T + transform[:3, 3] for p in parts]


def judge_grasps(
    obj: JudgeObject,
    grasps: np.ndarray,
    gripper: GripperSpec,
    params: JudgeParams = JudgeParams(),
    rng: np.random.Generator | None = None,
    cache_dir: Path | None = None,
    neighbours: list[tuple[JudgeObject, np.ndarray]] = (),
    transform: np.ndarray | None = None,
) -> tuple[np.ndarray, Counter]:
    """Success rates of ``grasps`` on one object (in a scene, where ``transform`` puts it
    among ``neighbours``, as ``Judge`` takes them).

    Parameters
    ----------
    grasps : (n, 4) float64, x, y, z (metres, world frame; z the grasp plane) and phi (rad)

    Returns
    -------
    rates : (n,) float64 in [0, 1], the share of ``params.attempts`` noisy attempts that held
    outcomes : Counter of every attempt's outcome (OUTCOMES)
    """
    judge = Judge(obj, gripper, params, cache_dir, neighbours, transform)
    rng = np.random.default_rng(0) if rng is None else rng
    rates = np.zeros(len(grasps))
    total: Counter = Counter()
    for i, grasp in enumerate(np.asarray(grasps, np.float64)):
        rates[i], outcomes = judge.success_rate(grasp, rng)
        total.update(outcomes)
    return rates, total


def judge_labels(rates: np.ndarray, params: JudgeParams = JudgeParams()) -> np.ndarray:
    """(n,) int8: 1 where the success rate reaches the threshold fixed in advance."""
    return (np.asarray(rates) >= params.success_threshold).astype(np.int8)
