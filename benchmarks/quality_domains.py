"""The quality experiment's simulated grasp tests: each network's top grasp, and each
floor's, executed at random in-plane poses in two domains, the MuJoCo judge with execution
noise and PyBullet's nominal trial, and their success rates and paired comparisons."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import ray

from gmd.benchmarks.quality_params import QualityParams
from gmd.benchmarks.quality_stats import sign_test, wilson_interval
from gmd.schema.export import object_mask
from gmd.workers.corpus import CorpusEntry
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


def floor_grasp(
    view: GraspView, rng: np.random.Generator, max_opening: float, kind: str
) -> dict[str, float]:
    """A floor's grasp in ``view``: the centre of the object's pixels (``centroid``) or a
    pixel of the object drawn uniformly (``random_pixel``), a uniformly random axis, opened
    fully. An image that shows none of the object gets the image centre."""
    mask = object_mask(view.depth, view.intrinsics, view.extrinsics)
    h, w = view.depth.shape
    pixels = np.argwhere(mask)
    if not len(pixels):
        v, u = (h - 1) / 2, (w - 1) / 2
    elif kind == "centroid":
        v, u = pixels.mean(axis=0)
    elif kind == "random_pixel":
        v, u = pixels[rng.integers(len(pixels))]
    else:
        raise ValueError(f"unknown floor {kind!r}; known: {', '.join(FLOORS)}")
    seen = view.depth[mask] if mask.any() else view.depth[view.depth > 0]
    width_px = max_opening * view.intrinsics[0, 0] / float(np.median(seen))
    return {
        "u": float(u),
        "v": float(v),
        "angle": rng.uniform(-np.pi / 2, np.pi / 2),
        "width_px": width_px,
    }


def simulated_attempts(
    params: QualityParams,
    seed: int,
    test_objects: list[str],
    entries: dict[str, CorpusEntry],
    models: dict[str, Any],
    jaw_px: float,
    cache_dir: str | None = None,
) -> list[dict[str, Any]]:
    """Each model's top grasp, and each floor's, on each test object at ``params.poses``
    random in-plane poses, executed in both domains; every model and floor sees the same
    pose and the same image.

    The images are rendered and the grasps predicted here; each object's attempts are then
    executed in one Ray task (``execute_attempts``).

    Returns
    -------
    attempts : one dict per (object, pose): ``seed``, ``object_id``, ``pose`` (yaw, offset),
        and per domain (``judge``, ``pybullet``) 0/1 success per model (``models``' order)
        and floor, with the judge's outcome per name under ``judge_outcome``
    """
    # The network needs PyTorch, an optional extra: imported where it is used.
    from gmd.benchmarks.grasp_net import network_input, predict_maps, top_grasp

    job = params.job_params()
    task = ray.remote(num_cpus=1)(execute_attempts)
    refs = []
    for k, object_id in enumerate(test_objects):
        tester = GraspTester(entries[object_id], job, Path(cache_dir) if cache_dir else None)
        planned = []
        for attempt in range(params.poses):
            rng = np.random.default_rng([seed, k, attempt])
            pose = InPlanePose.random(rng, params.max_offset)
            view = tester.view(pose, rng)
            x = network_input(view.depth, params.net)[None]
            grasps = {}
            for policy, net in models.items():
                grasp = top_grasp(predict_maps(net, x)[0], params.net, jaw_px)
                ((u, v),) = grasp.center
                grasps[policy] = {
                    "u": float(u),
                    "v": float(v),
                    "angle": float(grasp.angle[0]),
                    "width_px": float(grasp.width[0]),
                }
            for floor in FLOORS:
                grasps[floor] = floor_grasp(view, rng, job.gripper.max_opening, floor)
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
        for name, grasp in plan["grasps"].items():
            outcome = tester.execute(view, **grasp, jaw_px=jaw_px)
            row["pybullet"][name] = int(outcome.success)
            result = judge.attempt(
                view.pose.to_object_frame(outcome.center, outcome.phi),
                AttemptNoise.draw(judge_params, rng),
            )
            row["judge"][name] = int(result == "held")
            row["judge_outcome"][name] = result
        rows.append(row)
    return rows


def attempt_names(attempts: list[dict[str, Any]]) -> list[str]:
    """The models and then the floors the attempts tried, in their order."""
    return list(attempts[0]["judge"]) if attempts else list(FLOORS)


def summarise_attempts(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """Per domain: success rate with its 95 % Wilson interval per model and floor, every
    pair (a trained policy against any name after it) on the same attempts (wins, losses,
    exact sign test), and the success rate per group of objects."""
    names = attempt_names(attempts)
    models = [n for n in names if n not in FLOORS]
    summary: dict[str, Any] = {}
    for domain in DOMAINS:
        outcomes = {name: np.array([a[domain][name] for a in attempts], int) for name in names}
        rates = {}
        for name in names:
            low, high = wilson_interval(int(outcomes[name].sum()), len(outcomes[name]))
            rates[name] = {
                "successes": int(outcomes[name].sum()),
                "attempts": len(outcomes[name]),
                "rate": float(outcomes[name].mean()) if len(attempts) else 0.0,
                "interval_95": [low, high],
            }
        paired = {}
        for i, first in enumerate(models):
            for second in names[i + 1 :]:
                wins = int(((outcomes[first] == 1) & (outcomes[second] == 0)).sum())
                losses = int(((outcomes[first] == 0) & (outcomes[second] == 1)).sum())
                paired[f"{first} vs {second}"] = {
                    "wins": wins,
                    "losses": losses,
                    "sign_test_p": sign_test(wins, losses),
                }
        by_group = {}
        member = np.array([a.get("group", "?") for a in attempts], object)
        for group in dict.fromkeys(member):
            mine = member == group
            by_group[group] = {
                "attempts": int(mine.sum()),
                **{name: int(outcomes[name][mine].sum()) for name in names},
            }
        summary[domain] = {"rates": rates, "paired": paired, "by_group": by_group}
    return summary
