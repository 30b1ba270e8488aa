"""The independent judge: grasp outcomes in MuJoCo, built apart from the PyBullet trials.

Its own gripper model (MJCF generated from the ``GripperSpec``), its own convex decomposition
of the prepared mesh (CoACD, not PyBullet's VHACD), MuJoCo's contact model, and execution
noise on every attempt. It reads nothing of the 36 metrics or of the PyBullet trials (an
import-linter contract in pyproject.toml says so), so labels drawn from it are a truth the
evaluator does not already see.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gmd.workers.gripper import GripperSpec

GRAVITY = 9.81
DECOMPOSITION_VERSION = "1"
# Why an attempt failed, in the order the attempt can fail; "held" is a success.
OUTCOMES = ("approach", "closing", "lift", "tug", "shake", "unstable", "held")


@dataclass(frozen=True)
class JudgeParams:
    """How the judge attempts a grasp, and the label rule.

    The label rule (``success_threshold``) was fixed before any evaluator was trained on
    the judge's labels: a grasp is positive when at least 80 % of its noisy attempts hold
    the object through the lift, the tugs and the shake. A label for a robot should mark a
    grasp that works under the errors a real arm makes, not one that works when nothing
    goes wrong (a success rate near 0.5 is a coin); 0.8 leaves room for one attempt in
    five failing from noise the real cell may not have.
    """

    attempts: int = 20
    success_threshold: float = 0.8
    # Execution noise, drawn per attempt.
    position_noise: float = 0.003  # m, sd of the grasp centre along x and y
    height_noise: float = 0.002  # m, sd of the grasp plane's height
    angle_noise: float = 0.05  # rad (about 3 degrees), sd of the closing axis
    friction_spread: float = 0.2  # pad friction times U(1 - s, 1 + s)
    mass_spread: float = 0.2  # object mass (and inertia) times U(1 - s, 1 + s)
    com_noise: float = 0.003  # m, sd of the centre of mass's offset along each axis
    # The attempt.
    timestep: float = 0.002  # s
    approach_clearance: float = 0.02  # m above the object's top where the tips start
    approach_speed: float = 0.25  # m/s straight down
    close_speed: float = 0.15  # m/s per finger before contact (the joint's damping)
    open_force: float = 2.0  # N holding each finger open on the approach
    grip_time: float = 0.05  # s the grip settles after the fingers stop
    lift_height: float = 0.10  # m
    lift_time: float = 0.5  # s
    hold_time: float = 0.3  # s
    tug_fraction: float = 0.5  # tug force as a share of the object's weight
    tug_time: float = 0.12  # s in each of five directions (+-x, +-y, down)
    shake_amplitude: float = 0.015  # m; at 3 Hz the hand peaks at 0.54 g
    shake_frequency: float = 3.0  # Hz, one cycle along the closing axis, one across it
    # Held: risen this share of the lift, in touch with both fingers, and moved in the hand
    # at most held_slip and held_tilt since the fingers closed.
    held_lift_fraction: float = 0.5
    held_slip: float = 0.02  # m
    held_tilt: float = 0.35  # rad (20 degrees)
    table_friction: float = 0.5
    # Convex decomposition (CoACD): concavity threshold and most parts; meshes whose volume
    # is at least convex_ratio of their hull's are taken as their hull.
    coacd_threshold: float = 0.08
    max_convex_parts: int = 12
    convex_ratio: float = 0.95

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class JudgeObject:
    """What the judge needs of a prepared object.

    Attributes
    ----------
    vertices : (v, 3) float64, metres, world frame, resting on the table (z >= 0)
    faces : (f, 3) int64
    mass : float, kg
    com : (3,) float64, metres, world frame
    """

    vertices: np.ndarray
    faces: np.ndarray
    mass: float
    com: np.ndarray

    @classmethod
    def from_mesh(cls, mesh, mass: float, com) -> JudgeObject:
        return cls(
            np.asarray(mesh.vertices, np.float64),
            np.asarray(mesh.faces, np.int64),
            float(mass),
            np.asarray(com, np.float64),
        )

    def content_hash(self) -> str:
        digest = hashlib.sha256()
        digest.update(np.round(self.vertices, 7).tobytes())
        digest.update(self.faces.tobytes())
        return digest.hexdigest()[:32]


# -- convex decomposition -----------------------------------------------------------------


def convex_parts(obj: JudgeObject, params: JudgeParams, cache_dir: Path | None = None):
    """The object's convex parts for collision: its hull when it is nearly convex, else
    CoACD's decomposition (cached under ``cache_dir/judge`` by mesh and parameters).

    CoACD runs in a child process: its library, loaded before PyBullet's in one process,
    breaks PyBullet's mesh loading, and a decomposition's memory ends with the child.

    Returns
    -------
    parts : list of (k, 3) float64 arrays, each part's vertices, metres, world frame
    """
    import trimesh

    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    hull = mesh.convex_hull
    if not mesh.is_watertight or mesh.volume >= params.convex_ratio * hull.volume:
        return [np.asarray(hull.vertices)]
    key_source = json.dumps(
        [obj.content_hash(), params.coacd_threshold, params.max_convex_parts, DECOMPOSITION_VERSION]
    )
    key = hashlib.sha256(key_source.encode()).hexdigest()[:32]
    cache = Path(cache_dir) / "judge" if cache_dir else None
    cached = cache / f"{key}.npz" if cache else None
    if cached is not None and cached.exists():
        return _read_parts(cached)
    with tempfile.TemporaryDirectory(prefix="gmd-judge-") as work:
        source, target = Path(work) / "mesh.npz", Path(work) / "parts.npz"
        np.savez(source, vertices=obj.vertices, faces=obj.faces)
        command = [sys.executable, "-m", "gmd.workers.judge", "decompose", str(source)]
        command += [str(target), str(params.coacd_threshold), str(params.max_convex_parts)]
        done = subprocess.run(command, capture_output=True, text=True, timeout=900)
        if done.returncode != 0 or not target.exists():
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"convex decomposition failed: {tail[0]}")
        parts = _read_parts(target)
        if cached is not None:
            # Here, not at the top: the decompose child imports this module, and gmd.schema
            # would cost it pyarrow's import.
            from gmd.schema.files import staged

            # Moved, not renamed: the temporary folder may lie on another filesystem.
            with staged(cached, directory=False, existing="replace") as temp:
                shutil.move(target, temp)
    return parts


def _read_parts(path: Path) -> list[np.ndarray]:
    with np.load(path) as data:
        vertices, sizes = data["vertices"], data["sizes"]
    return np.split(vertices, np.cumsum(sizes)[:-1])


def _decompose(source: str, target: str, threshold: float, max_parts: int) -> None:
    import coacd

    coacd.set_log_level("error")
    with np.load(source) as data:
        mesh = coacd.Mesh(data["vertices"], data["faces"])
    found = coacd.run_coacd(
        mesh,
        threshold=threshold,
        max_convex_hull=max_parts,
        preprocess_resolution=30,
        resolution=1000,
        mcts_iterations=60,
        mcts_nodes=12,
        seed=0,
    )
    parts = [np.asarray(v, np.float64) for v, _ in found if len(v) >= 4]
    np.savez(
        target,
        vertices=np.concatenate(parts),
        sizes=np.array([len(p) for p in parts], np.int64),
    )


# -- the model ----------------------------------------------------------------------------


def _numbers(values) -> str:
    return " ".join(f"{v:.7g}" for v in np.ravel(values))


def _box_inertia(mass: float, size: tuple[float, float, float]) -> str:
    sx, sy, sz = size
    return _numbers(
        [mass * (sy**2 + sz**2) / 12, mass * (sx**2 + sz**2) / 12, mass * (sx**2 + sy**2) / 12]
    )


def object_inertia(obj: JudgeObject) -> np.ndarray:
    """(3, 3) float64, kg m^2: the object's inertia about its centre of mass, from its mesh
    (its hull where the mesh is open) at uniform density."""
    import trimesh

    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    if not (mesh.is_watertight and mesh.volume > 0):
        mesh = mesh.convex_hull
    return np.asarray(mesh.moment_inertia) * obj.mass / mesh.volume


def judge_mjcf(
    parts: list[np.ndarray], obj: JudgeObject, gripper: GripperSpec, params: JudgeParams
) -> str:
    """MJCF text of the table, the object (free, its convex parts as mesh geoms) and the
    gripper: a palm on x, y, z slides and a yaw hinge, two fingers on slides closing along
    the palm's x, each pushed by a motor of at most the gripper's force limit.

    The hand's origin is the grasp point (the centre between the fingers at grasp-plane
    height), as in the gripper's URDF, so hand joint positions are grasp poses.
    """
    half_open = gripper.max_opening / 2
    t, w, length = gripper.finger_thickness, gripper.finger_width, gripper.finger_length
    finger_z = length / 2 - gripper.tip_depth
    palm = gripper.palm_size
    palm_z = gripper.reach + palm[2] / 2
    mu, table_mu = gripper.friction, params.table_friction
    # Below the close speed the finger slides freely; at rest in the grip its damping is
    # silent and the whole motor force presses on the object.
    finger_damping = gripper.force_limit / params.close_speed
    hand_mass = gripper.palm_mass + 2 * gripper.finger_mass
    inertia = object_inertia(obj)
    force_range = f"{-gripper.force_limit} {gripper.force_limit}"
    assets = "".join(f'<mesh name="part{i}" vertex="{_numbers(p)}"/>' for i, p in enumerate(parts))
    object_geoms = "".join(
        f'<geom name="object{i}" type="mesh" mesh="part{i}" group="1"/>' for i in range(len(parts))
    )
    full_inertia = _numbers(inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]])

    def finger(name: str, sign: int) -> str:
        size = (t / 2, w / 2, length / 2)
        return (
            f'<body name="{name}" pos="{-sign * (half_open + t / 2)} 0 0" gravcomp="1">'
            f'<inertial pos="0 0 {finger_z}" mass="{gripper.finger_mass}" '
            f'diaginertia="{_box_inertia(gripper.finger_mass, (t, w, length))}"/>'
            f'<joint name="{name}" type="slide" axis="{sign} 0 0" range="0 {half_open}" '
            f'damping="{finger_damping}" solreflimit="0.004 1"/>'
            f'<geom name="{name}" type="box" size="{_numbers(size)}" pos="0 0 {finger_z}" '
            f'priority="1" friction="{mu} {mu * gripper.pad_radius} 0.0001"/>'
            "</body>"
        )

    # A stiff servo, 1 mm under a 40 N pull; the armature (1 kg) keeps it stable at the
    # time step, and the damping is critical for the hand with its armature.
    hand_gain = 40_000.0
    slide = f'type="slide" armature="1" damping="{2 * np.sqrt(hand_gain * (1 + hand_mass)):.1f}"'
    return f"""<mujoco model="gmd_judge">
<compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
<option timestep="{params.timestep}" integrator="implicitfast" cone="elliptic" impratio="10"
 gravity="0 0 {-GRAVITY}"/>
<default><geom condim="4" friction="{table_mu} 0.005 0.0001"/></default>
<asset>{assets}</asset>
<worldbody>
<geom name="table" type="plane" size="2 2 0.05"/>
<body name="object">
<freejoint name="object"/>
<inertial pos="{_numbers(obj.com)}" mass="{obj.mass}" fullinertia="{full_inertia}"/>
{object_geoms}
</body>
<body name="hand" gravcomp="1">
<inertial pos="0 0 {palm_z}" mass="{gripper.palm_mass}"
 diaginertia="{_box_inertia(gripper.palm_mass, palm)}"/>
<joint name="hand_x" axis="1 0 0" {slide}/>
<joint name="hand_y" axis="0 1 0" {slide}/>
<joint name="hand_z" axis="0 0 1" {slide}/>
<joint name="hand_yaw" type="hinge" axis="0 0 1" armature="0.05" damping="20"/>
<geom name="palm" type="box" size="{_numbers(np.asarray(palm) / 2)}" pos="0 0 {palm_z}"/>
{finger("finger_left", 1)}{finger("finger_right", -1)}
</body>
</worldbody>
<actuator>
<position name="hand_x" joint="hand_x" kp="{hand_gain}"/>
<position name="hand_y" joint="hand_y" kp="{hand_gain}"/>
<position name="hand_z" joint="hand_z" kp="{hand_gain}"/>
<position name="hand_yaw" joint="hand_yaw" kp="200"/>
<motor name="finger_left" joint="finger_left" ctrlrange="{force_range}"/>
<motor name="finger_right" joint="finger_right" ctrlrange="{force_range}"/>
</actuator>
</mujoco>"""


# -- attempts -----------------------------------------------------------------------------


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
    """One object in MuJoCo with the gripper; ``attempt`` runs one grasp attempt.

    Parameters
    ----------
    obj : the prepared object
    gripper : the gripper whose grasps are judged
    params : the attempt, the noise and the label rule
    cache_dir : cache root for the convex decomposition (none: not cached)
    """

    def __init__(
        self,
        obj: JudgeObject,
        gripper: GripperSpec,
        params: JudgeParams = JudgeParams(),
        cache_dir: Path | None = None,
    ):
        import mujoco

        self._mj = mujoco
        self.obj, self.gripper, self.params = obj, gripper, params
        self.parts = convex_parts(obj, params, cache_dir)
        self.model = mujoco.MjModel.from_xml_string(judge_mjcf(self.parts, obj, gripper, params))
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
        self._membership: dict[bytes, np.ndarray] = {}
        self._nominal = {
            "mass": float(model.body_mass[self._object]),
            "inertia": model.body_inertia[self._object].copy(),
            "ipos": model.body_ipos[self._object].copy(),
            "friction": model.geom_friction[self._fingers].copy(),
        }
        self.top = float(obj.vertices[:, 2].max())
        self._rest = self._settle()

    # -- state ----------------------------------------------------------------------------

    def _settle(self) -> np.ndarray:
        """The object's free-joint position after resting on the table with the hand away."""
        mj, data = self._mj, self.data
        mj.mj_resetData(self.model, data)
        self._park_hand()
        mj.mj_forward(self.model, data)
        mj.mj_step(self.model, data, nstep=int(0.2 / self.params.timestep))
        return data.qpos[:7].copy()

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
        data.qpos[:7] = self._rest
        # The tips start approach_clearance above the object's top.
        start = self.top + p.approach_clearance + self.gripper.tip_depth
        data.qpos[7:11] = (x, y, start, phi)
        data.ctrl[:4] = (x, y, start, phi)
        data.ctrl[4:6] = -p.open_force
        mj.mj_forward(model, data)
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
        """Lower the open hand from ``start`` to ``z``; False when it touches the object
        or the table on the way (then the grasp lands on the object or cannot be reached)."""
        n = self._steps(max(start - z, 0.0) / self.params.approach_speed)
        settle = self._steps(0.05)
        obstacles = np.r_[self._object_geoms, self._table]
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


def judge_grasps(
    obj: JudgeObject,
    grasps: np.ndarray,
    gripper: GripperSpec,
    params: JudgeParams = JudgeParams(),
    rng: np.random.Generator | None = None,
    cache_dir: Path | None = None,
) -> tuple[np.ndarray, Counter]:
    """Success rates of ``grasps`` on one object.

    Parameters
    ----------
    grasps : (n, 4) float64, x, y, z (metres, world frame; z the grasp plane) and phi (rad)

    Returns
    -------
    rates : (n,) float64 in [0, 1], the share of ``params.attempts`` noisy attempts that held
    outcomes : Counter of every attempt's outcome (OUTCOMES)
    """
    judge = Judge(obj, gripper, params, cache_dir)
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


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "decompose":
    _decompose(sys.argv[2], sys.argv[3], float(sys.argv[4]), int(sys.argv[5]))
