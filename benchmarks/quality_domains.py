"""The quality experiment's simulated grasp tests: each network's best distinct grasps, and
each floor's, executed at random in-plane poses in two domains, the MuJoCo judge with
execution noise and PyBullet's nominal trial, and their success rates (the top grasp, and
the precision of the ``top_k`` best) and paired comparisons, overall and per group."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import ray

from gmd.benchmarks.quality_params import QualityParams
from gmd.benchmarks.quality_stats import sign_test, wilson_interval
from gmd.schema.export import object_mask
from gmd.workers.corpus import CorpusEntry
from gmd.workers.generated import RECIPES
from gmd.workers.grasp_execution import GraspTester, GraspView, InPlanePose
from gmd.workers.judge import JudgeObject, JudgeParams
from gmd.workers.judge_attempts import AttemptNoise, Judge
from gmd.workers.objects import object_rng
from gmd.workers.params import JobParams
from gmd.workers.preparation import default_cache_root

FLOORS = ("centroid", "random_pixel")
# The independent domain first: it is the one the goals are judged in.
DOMAINS = ("judge", "pybullet")


def judge_for(entry: CorpusEntry, job: JobParams, params: JudgeParams, cache_dir) -> tuple:
    tester = GraspTester(entry, job, Path(cache_dir) if cache_dir else None)
    prepared = tester.prepared
    judge = Judge(
        JudgeObject.from_mesh(prepared.mesh, prepared.mass, prepared.com),
        job.gripper,
        params,
        Path(cache_dir) if cache_dir else default_cache_root(),
    )
    return tester, judge


def floor_grasps(
    view: GraspView, rng: np.random.Generator, max_opening: float, kind: str, k: int = 1
) -> list[dict[str, float]]:
    """A floor's ``k`` grasps in ``view``: the centre of the object's pixels (``centroid``,
    each grasp with its own axis) or pixels of the object drawn uniformly
    (``random_pixel``), each axis uniformly random, opened fully. An image that shows none
    of the object gets the image centre."""
    mask = object_mask(view.depth, view.intrinsics, view.extrinsics)
    h, w = view.depth.shape
    pixels = np.argwhere(mask)
    if kind not in FLOORS:
        raise ValueError(f"unknown floor {kind!r}; known: {', '.join(FLOORS)}")
    width_px = opening_pixels(view.depth, mask, view.intrinsics, max_opening)
    grasps = []
    for _ in range(k):
        if not len(pixels):
            v, u = (h - 1) / 2, (w - 1) / 2
        elif kind == "centroid":
            v, u = pixels.mean(axis=0)
        else:
            v, u = pixels[rng.integers(len(pixels))]
        angle = rng.uniform(-np.pi / 2, np.pi / 2)
        grasps.append({"u": float(u), "v": float(v), "angle": angle, "width_px": width_px})
    return grasps


def opening_pixels(
    depth: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray, max_opening: float
) -> float:
    """The gripper's full opening in pixels at the median depth of the ``mask``ed pixels
    (of every pixel that hit something where the mask is empty; 1 where none did)."""
    seen = depth[mask] if mask.any() else depth[depth > 0]
    return max_opening * intrinsics[0, 0] / float(np.median(seen)) if len(seen) else 1.0


def simulated_attempts(
    params: QualityParams,
    seed: int,
    test_objects: list[str],
    entries: dict[str, CorpusEntry],
    models: dict[str, Any],
    jaw_px: float,
    cache_dir: str | None = None,
) -> list[dict[str, Any]]:
    """Each model's ``params.top_k`` best distinct grasps, and each floor's, on each test
    object at ``params.poses`` random in-plane poses, executed in both domains; every model
    and floor sees the same pose and the same image.

    The images are rendered, cropped as in training and the grasps predicted here; each
    object's attempts are then executed in one Ray task (``execute_attempts``).

    Returns
    -------
    attempts : one dict per (object, pose): ``seed``, ``object_id``, ``pose`` (yaw, offset),
        and per domain (``judge``, ``pybullet``) per model (``models``' order) and floor
        the 0/1 outcome of each of its grasps, best first, with the judge's outcomes per
        name under ``judge_outcome``
    """
    # The network needs PyTorch, an optional extra: imported where it is used.
    from gmd.benchmarks.grasp_net import (
        crop_origin,
        cropped,
        network_input,
        predict_maps,
        top_grasps,
    )

    job = params.job_params()
    crop = params.net.crop
    task = ray.remote(num_cpus=1)(execute_attempts)
    refs = []
    for k, object_id in enumerate(test_objects):
        tester = GraspTester(entries[object_id], job, Path(cache_dir) if cache_dir else None)
        planned = []
        for attempt in range(params.poses):
            rng = np.random.default_rng([seed, k, attempt])
            pose = InPlanePose.random(rng, params.max_offset)
            view = tester.view(pose, rng)
            top, left = crop_origin(view.depth, view.intrinsics, view.extrinsics, crop)
            x = network_input(cropped(view.depth, (top, left), crop), params.net)[None]
            grasps = {}
            for policy, net in models.items():
                found = top_grasps(predict_maps(net, x)[0], params.net, jaw_px, params.top_k)
                grasps[policy] = [
                    {
                        "u": float(u + left),
                        "v": float(v + top),
                        "angle": float(angle),
                        "width_px": float(width),
                    }
                    for (u, v), angle, width in zip(
                        found.center, found.angle, found.width, strict=True
                    )
                ]
            for floor in FLOORS:
                grasps[floor] = floor_grasps(
                    view, rng, job.gripper.max_opening, floor, params.top_k
                )
            planned.append({"attempt": attempt, "view": view, "grasps": grasps})
        refs.append(
            task.remote(entries[object_id], job, params.judge, cache_dir, planned, jaw_px, seed)
        )
    return [row for rows in ray.get(refs) for row in rows]


def execute_attempts(
    entry: CorpusEntry,
    job: JobParams,
    judge_params: JudgeParams,
    cache_dir: str | None,
    planned: list[dict[str, Any]],
    jaw_px: float,
    seed: int,
) -> list[dict[str, Any]]:
    """One object's planned attempts in both domains: PyBullet's nominal trial
    (``GraspTester.execute``) and one noisy attempt of the MuJoCo judge of the same world
    grasp, taken into the object's frame (``InPlanePose.to_object_frame``)."""
    tester, judge = judge_for(entry, job, judge_params, cache_dir)
    # The noise of every attempt is drawn afresh, from the run's seed and the object.
    rng = object_rng(seed, f"quality-test:{entry.object_id}")
    rows = []
    for plan in planned:
        view: GraspView = plan["view"]
        row: dict[str, Any] = {
            "seed": seed,
            "object_id": entry.object_id,
            "pose": {"yaw": view.pose.yaw, "offset": list(view.pose.offset)},
            "pybullet": {},
            "judge": {},
            "judge_outcome": {},
        }
        for name, grasps in plan["grasps"].items():
            for domain in ("pybullet", "judge", "judge_outcome"):
                row[domain][name] = []
            for grasp in grasps:
                outcome = tester.execute(view, **grasp, jaw_px=jaw_px)
                row["pybullet"][name].append(int(outcome.success))
                result = judge.attempt(
                    view.pose.to_object_frame(outcome.center, outcome.phi),
                    AttemptNoise.draw(judge_params, rng),
                )
                row["judge"][name].append(int(result == "held"))
                row["judge_outcome"][name].append(result)
        rows.append(row)
    return rows


def attempt_names(attempts: list[dict[str, Any]]) -> list[str]:
    """The models and then the floors the attempts tried, in their order."""
    return list(attempts[0]["judge"]) if attempts else list(FLOORS)


def group_family(group: str) -> str:
    """The size family of an object's group: ``realistic`` (the realistic kind), the
    generated adversarial kind's recipes as ``adversarial`` (at the opening, the hard set),
    else the corpus (``household``, ``random_urdfs``, a directory)."""
    if group.startswith("realistic/"):
        return "realistic"
    return "adversarial" if group in RECIPES else group


def summarise_attempts(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """Per domain, over all attempts and per size family (``group_family``): each model's
    and floor's top-grasp success and the precision of its grasps (all ``top_k`` of each
    image) with 95 % Wilson intervals, and every pair (a trained policy against any name
    after it) compared on the same images (wins, losses, exact sign test), for the top
    grasp and for the images' precision; and the top grasp's successes per group."""
    names = attempt_names(attempts)
    families = np.array([group_family(a.get("group", "?")) for a in attempts], object)
    summary: dict[str, Any] = {}
    for domain in DOMAINS:
        outcomes = {
            name: np.array([a[domain][name] for a in attempts], int).reshape(len(attempts), -1)
            for name in names
        }
        parts = {"all": np.ones(len(attempts), bool)}
        parts.update({f: families == f for f in dict.fromkeys(families)})
        summary[domain] = {
            part: _compared(names, {n: o[chosen] for n, o in outcomes.items()})
            for part, chosen in parts.items()
        }
        member = np.array([a.get("group", "?") for a in attempts], object)
        summary[domain]["by_group"] = {
            group: {
                "attempts": int((member == group).sum()),
                **{n: int(outcomes[n][member == group, 0].sum()) for n in names},
            }
            for group in dict.fromkeys(member)
        }
    return summary


def _compared(names: list[str], outcomes: dict[str, np.ndarray]) -> dict[str, Any]:
    """Rates and paired comparisons of (images, k) 0/1 outcomes: ``top`` (each image's
    first grasp) and ``precision`` (all its grasps; a pair compares images by how many of
    their grasps held)."""
    models = [n for n in names if n not in FLOORS]
    result: dict[str, Any] = {}
    for scored, pick in (("top", lambda o: o[:, :1]), ("precision", lambda o: o)):
        chosen = {name: pick(outcomes[name]) for name in names}
        rates = {}
        for name in names:
            successes, tried = int(chosen[name].sum()), int(chosen[name].size)
            low, high = wilson_interval(successes, tried)
            rates[name] = {
                "successes": successes,
                "attempts": tried,
                "rate": successes / tried if tried else 0.0,
                "interval_95": [low, high],
            }
        paired = {}
        for i, first in enumerate(models):
            for second in names[i + 1 :]:
                a, b = chosen[first].sum(axis=1), chosen[second].sum(axis=1)
                wins, losses = int((a > b).sum()), int((a < b).sum())
                paired[f"{first} vs {second}"] = {
                    "wins": wins,
                    "losses": losses,
                    "sign_test_p": sign_test(wins, losses),
                }
        result[scored] = {"rates": rates, "paired": paired}
    return result
