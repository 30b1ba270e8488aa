"""Clear the table: detectors' grasps executed on cluttered scenes until the table is empty.

As GR-ConvNet's clutter protocol, in the judge's domain. Each test scene is dropped and
settled as a job's scenes are (PyBullet, ``settle_scene``); then, attempt after attempt:
- one depth image from a random viewpoint of the job's cameras (``render_scene``);
- the detector's best grasp among the pixels above the table (``on_objects``; a floor's
  grasp, ``clutter_floor``), taken to the world by the rules ``GraspTester.execute``
  states (``image_grasp_to_world``);
- its target is the object covering most of the grasp rectangle (instance mask); a grasp
  whose rectangle shows no object is a failed attempt (``empty``);
- the MuJoCo judge attempts it once, with execution noise, on that object among all the
  others, each from its own decomposition (``Judge`` with neighbours);
- a grasp that holds takes its object away, and the rest settle again (``resettle``); one
  that fails leaves the scene as it was.

A scene ends when the table is empty or after ``attempts_per_object`` attempts for each of
its objects. The score is objects cleared per attempt. Every detector and floor starts
from the same settled scene, and its random draws (viewpoints, noise) come from the same
seeded generator, so the first image each one sees is the same.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from gmd.benchmarks.quality_domains import opening_pixels
from gmd.benchmarks.quality_params import NetParams
from gmd.schema.export import object_mask
from gmd.workers.grasp_execution import image_grasp_to_world, rectangle_pixels
from gmd.workers.judge import JudgeObject, JudgeParams
from gmd.workers.judge_attempts import AttemptNoise, Judge
from gmd.workers.objects import object_rng, prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.scene_draws import SceneDraw
from gmd.workers.scenes import render_scene, resettle, settle_scene

CLUTTER_FLOORS = ("centroid", "random_pixel")


@dataclass(frozen=True)
class ClearTableParams:
    """The clutter test's scenes and its limit.

    Attributes
    ----------
    scene_objects : MIN:MAX objects a scene holds, for the training scenes and the test ones
    train_scenes : scenes the scene-trained detector learns from (0: as many as hold each
        training object twice on average)
    test_scenes : test scenes per seed, drawn from the test objects
    attempts_per_object : a scene ends after this many attempts per object it held
    on_objects : a detector's best grasp is taken among the pixels the depth shows above
        the table (a table-plane segmentation, as picking systems crop their workspace),
        not over the whole image. Set after the first full run, where it was off: half the
        scene-trained detector's grasps landed on bare table, many in an image corner
        (BENCHMARKS.md). The floors pick on those pixels regardless
    """

    scene_objects: str = "3:5"
    train_scenes: int = 0
    test_scenes: int = 30
    attempts_per_object: int = 2
    on_objects: bool = True

    @classmethod
    def quick(cls) -> ClearTableParams:
        """Two-object scenes, three to learn from, two to clear: every step in a minute."""
        return cls(scene_objects="2:2", train_scenes=3, test_scenes=2, attempts_per_object=1)

    @property
    def scene_range(self) -> tuple[int, int]:
        low, high = (int(part) for part in self.scene_objects.split(":"))
        return low, high


def clutter_floor(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    rng: np.random.Generator,
    max_opening: float,
    kind: str,
) -> tuple[float, float, float, float]:
    """A floor's grasp (u, v, angle, width_px) in a depth image of clutter, from the depth
    alone: ``centroid``, the centre of the largest connected patch of pixels above the
    table (most often one object), or ``random_pixel``, a pixel above the table drawn
    uniformly; the axis uniformly random, opened fully. Nothing above the table: the image
    centre."""
    if kind not in CLUTTER_FLOORS:
        raise ValueError(f"unknown floor {kind!r}; known: {', '.join(CLUTTER_FLOORS)}")
    mask = object_mask(depth, intrinsics, extrinsics)
    h, w = depth.shape
    angle = float(rng.uniform(-np.pi / 2, np.pi / 2))
    width_px = opening_pixels(depth, mask, intrinsics, max_opening)
    if not mask.any():
        return (w - 1) / 2, (h - 1) / 2, angle, width_px
    if kind == "centroid":
        patches, count = ndimage.label(mask)
        sizes = np.bincount(patches.ravel(), minlength=count + 1)[1:]
        pixels = np.argwhere(patches == 1 + int(np.argmax(sizes)))
        v, u = pixels.mean(axis=0)
    else:
        pixels = np.argwhere(mask)
        v, u = pixels[rng.integers(len(pixels))]
    return float(u), float(v), angle, width_px


def target_under(
    instance: np.ndarray, u: float, v: float, angle: float, width_px: float, jaw_px: float
) -> int | None:
    """The index (into the rendered meshes) of the object covering most pixels of the grasp
    rectangle, or None where the rectangle shows only the table."""
    rows, cols = rectangle_pixels(instance.shape, u, v, angle, width_px, jaw_px)
    seen = instance[rows, cols]
    seen = seen[seen > 0]
    return int(np.bincount(seen).argmax()) - 1 if len(seen) else None


def clear_scene(
    draw: SceneDraw,
    job: JobParams,
    judge_params: JudgeParams,
    cache_dir: str | None,
    models: dict[str, Any],
    net: NetParams,
    jaw_px: float,
    seed: int,
    attempts_per_object: int,
    on_objects: bool = True,
) -> dict[str, Any]:
    """One test scene cleared by each model (``models``: name -> network) and each floor
    (``on_objects``: as ``ClearTableParams``).

    Returns
    -------
    row : ``scene_id``, ``objects`` and per name ``attempts``, ``cleared`` and ``outcomes``
        (the judge's outcome of each attempt, ``empty`` where no object was under it)
    """
    cache = Path(cache_dir) if cache_dir else None
    prepared = [prepare_entry(e, job, cache, sandboxed=False).prepared for e in draw.entries]
    scene = settle_scene(draw.index, seed, list(draw.entries), prepared, job.gripper)
    row: dict[str, Any] = {
        "scene_id": scene.scene_id,
        "objects": len(prepared),
        "object_ids": list(scene.object_ids),
    }
    pickers = {
        name: _network_picker(model, net, jaw_px, on_objects) for name, model in models.items()
    }
    pickers.update({kind: _floor_picker(kind, job) for kind in CLUTTER_FLOORS})
    for name, picker in pickers.items():
        # The same generator for every name: the same first viewpoint and noise draws.
        rng = object_rng(seed, f"clear-the-table:{scene.scene_id}")
        row[name] = clear_until_empty(
            picker, prepared, scene.transforms, job, judge_params, cache, rng, attempts_per_object
        )
    return row


def clear_until_empty(
    picker, prepared, transforms, job, judge_params, cache, rng, per_object
) -> dict[str, Any]:
    """Attempts on one settled scene (``prepared`` objects lying at ``transforms``) until
    the table is empty or ``per_object`` attempts per object were made: each grasp
    ``picker(depth, intrinsics, extrinsics, rng)`` gives (u, v, angle, width_px) is
    attempted once by the judge on the object under it; a held one is taken away and the
    rest settle again."""
    gripper = job.gripper
    judged = [JudgeObject.from_mesh(p.mesh, p.mass, p.com) for p in prepared]
    transforms = np.array(transforms, np.float64)
    remaining = list(range(len(prepared)))
    camera = dataclasses.replace(job.camera, n_views=1)
    outcomes: list[str] = []
    # A judge per target while the scene stands: every attempt starts from the same rest,
    # so one built before an earlier failure judges as a new one would.
    judges: dict[int, Judge] = {}
    while remaining and len(outcomes) < per_object * len(prepared):
        meshes = [prepared[i].mesh.copy().apply_transform(transforms[i]) for i in remaining]
        images = render_scene(meshes, rng, camera)
        depth, instance = images.depth[0], images.instance[0]
        intrinsics, extrinsics = images.intrinsics[0], images.extrinsics[0]
        u, v, angle, width_px = picker(depth, intrinsics, extrinsics, rng)
        jaw_px = gripper.finger_width * intrinsics[0, 0] / float(np.median(depth[depth > 0]))
        center, phi, _, _ = image_grasp_to_world(
            depth, intrinsics, extrinsics, u, v, angle, width_px, job
        )
        under = target_under(instance, u, v, angle, width_px, jaw_px)
        noise = AttemptNoise.draw(judge_params, rng)
        if under is None:
            outcomes.append("empty")
            continue
        k = remaining[under]
        if k not in judges:
            others = [(judged[j], transforms[j]) for j in remaining if j != k]
            judges[k] = Judge(judged[k], gripper, judge_params, cache, others, transforms[k])
        outcome = judges[k].attempt(np.array([*center, phi]), noise)
        outcomes.append(outcome)
        if outcome == "held":
            judges.clear()
            remaining.remove(k)
            if remaining:
                left = [prepared[j] for j in remaining]
                transforms[remaining] = resettle(left, transforms[remaining], gripper)[0]
    return {
        "attempts": len(outcomes),
        "cleared": len(prepared) - len(remaining),
        "outcomes": outcomes,
    }


def _network_picker(model, net: NetParams, jaw_px: float, on_objects: bool):
    # The network needs PyTorch, an optional extra: imported where it is used.
    from gmd.benchmarks.grasp_net import network_input, predict_maps, top_grasps

    def pick(depth, intrinsics, extrinsics, rng) -> tuple[float, float, float, float]:
        # Fully convolutional: the whole image, whatever crop it learnt from.
        maps = predict_maps(model, network_input(depth, net)[None])[0]
        allowed = object_mask(depth, intrinsics, extrinsics) if on_objects else None
        found = top_grasps(maps, net, jaw_px, 1, allowed=allowed)
        (u, v), angle, width = found.center[0], found.angle[0], found.width[0]
        return float(u), float(v), float(angle), float(width)

    return pick


def _floor_picker(kind: str, job: JobParams):
    def pick(depth, intrinsics, extrinsics, rng) -> tuple[float, float, float, float]:
        return clutter_floor(depth, intrinsics, extrinsics, rng, job.gripper.max_opening, kind)

    return pick


def outcome_counts(rows: list[dict[str, Any]], names: list[str]) -> dict[str, dict[str, int]]:
    """Each name's attempts by outcome, over ``rows``."""
    return {
        name: dict(Counter(o for row in rows for o in row[name]["outcomes"]).most_common())
        for name in names
    }
