"""The independent judge's parameters and label rule, the object it judges, and the MuJoCo
model it judges it in: the object's convex parts (CoACD, cached) and the MJCF of the scene.

The judge gives grasp outcomes in MuJoCo, built apart from the PyBullet trials: its own
gripper model (MJCF generated from the ``GripperSpec``), its own convex decomposition of the
prepared mesh (CoACD, not PyBullet's VHACD), MuJoCo's contact model, and execution noise on
every attempt (the attempts are in ``gmd.workers.judge_attempts``). It reads nothing of the
36 metrics or of the PyBullet trials (an import-linter contract in pyproject.toml says so),
so labels drawn from it are a truth the evaluator does not already see.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gmd.workers.gripper import GripperSpec

GRAVITY = 9.81
DECOMPOSITION_VERSION = "1"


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
    # In a scene: a neighbour that moved this far during the attempt was dragged or lifted
    # with the object, and the attempt failed ("neighbour").
    neighbour_tolerance: float = 0.02  # m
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

    def moved(self, transform: np.ndarray) -> JudgeObject:
        """The object moved by ``transform`` (where it lies in a scene)."""
        rotation, shift = transform[:3, :3], transform[:3, 3]
        return JudgeObject(
            self.vertices @ rotation.T + shift, self.faces, self.mass, rotation @ self.com + shift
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
    # trimesh here and in object_inertia, not at the top: the decompose child imports this
    # module and needs none of it (0.7 s of import for every decomposition).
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


def _free_body(name: str, parts: list[np.ndarray], obj: JudgeObject) -> tuple[str, str]:
    """MJCF of a free body of convex mesh parts, and its assets: geoms ``<name><i>``."""
    inertia = object_inertia(obj)
    full_inertia = _numbers(inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]])
    assets = "".join(
        f'<mesh name="{name}_part{i}" vertex="{_numbers(p)}"/>' for i, p in enumerate(parts)
    )
    geoms = "".join(
        f'<geom name="{name}{i}" type="mesh" mesh="{name}_part{i}" group="1"/>'
        for i in range(len(parts))
    )
    body = (
        f'<body name="{name}"><freejoint name="{name}"/>'
        f'<inertial pos="{_numbers(obj.com)}" mass="{obj.mass}" fullinertia="{full_inertia}"/>'
        f"{geoms}</body>"
    )
    return body, assets


def judge_mjcf(
    parts: list[np.ndarray],
    obj: JudgeObject,
    gripper: GripperSpec,
    params: JudgeParams,
    neighbours: list[tuple[list[np.ndarray], JudgeObject]] = (),
) -> str:
    """MJCF text of the table, the object (free, its convex parts as mesh geoms) and the
    gripper: a palm on x, y, z slides and a yaw hinge, two fingers on slides closing along
    the palm's x, each pushed by a motor of at most the gripper's force limit. In a scene,
    each neighbour (its parts and itself, where it lies) is a free body ``neighbour<j>``,
    after the hand, so the object's and the hand's joints keep their places in ``qpos``.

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
    force_range = f"{-gripper.force_limit} {gripper.force_limit}"
    object_body, assets = _free_body("object", parts, obj)
    others = [_free_body(f"neighbour{j}", *n) for j, n in enumerate(neighbours)]
    assets += "".join(a for _, a in others)
    neighbour_bodies = "".join(b for b, _ in others)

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
{object_body}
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
{neighbour_bodies}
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


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "decompose":
    _decompose(sys.argv[2], sys.argv[3], float(sys.argv[4]), int(sys.argv[5]))
