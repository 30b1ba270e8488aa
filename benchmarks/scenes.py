"""``gmd bench scenes``: what labelling among neighbours costs, and how often the judge agrees.

The same objects are annotated twice with one recipe, once one at a time and once in
cluttered scenes (``--scene-objects``). The report gives, for each:
- CPU-seconds per labelled object, and the ratio (issue 34's goal: scenes at most twice);
- positives kept per labelled object, and confirmed positives per CPU-second;
- the independent judge's acceptance of a sample of kept positives. In a scene the judge
  builds the whole scene, every object from its own decomposition, and attempts the target
  among its neighbours with the same noise (goal: at least 80 %);
- the positives whose open hand, coming straight down, meets a neighbour, on the geometry
  (goal: none).

Both jobs label with one evaluator (``--evaluator``): the shipped one by default, which
was trained on single objects alone.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gmd.benchmarks.quality_corpora import experiment_corpus
from gmd.benchmarks.quality_params import experiment_preparation
from gmd.benchmarks.quality_stats import wilson_interval
from gmd.schema import open_dataset
from gmd.services.coordinator import run_job
from gmd.workers.judge import JudgeObject, JudgeParams
from gmd.workers.judge_attempts import Judge, judge_labels
from gmd.workers.objects import object_rng, prepare_entry
from gmd.workers.params import JobParams
from gmd.workers.rendering import CameraParams
from gmd.workers.scenes import in_approach, surface_samples


@dataclass(frozen=True)
class ScenesParams:
    """The comparison's corpus, scenes, recipe and judge.

    Attributes
    ----------
    corpus : an experiment corpus spec (``gmd.benchmarks.quality_corpora``); the default is
        realistic objects, their footprints' short sides over 20-90 % of the opening
    scene_objects, scenes : the scene job's ``--scene-objects`` and ``--scenes``
    judged : positives the judge attempts per scene, and per single object
    evaluator : the evaluator both jobs label with (``--evaluator``: a directory, a
        registered name, ``default``)
    without_neighbours : also judge each judged scene positive with its neighbours taken
        away, the object where it lay (``--without-neighbours``): whether the neighbours
        are what fails it
    """

    corpus: str = "realistic:24:5"
    scene_objects: str = "3:5"
    scenes: int = 12
    grid_step: float = 0.015
    n_angles: int = 10
    n_views: int = 2
    image_size: int = 240
    fill_in: str = "ranked"
    fill_in_budget: int = 48
    operating_point: str = "training"
    judged: int = 6
    judge: JudgeParams = field(default_factory=JudgeParams)
    seed: int = 0
    evaluator: str = "default"
    without_neighbours: bool = False

    @classmethod
    def quick(cls) -> ScenesParams:
        """Six objects in two scenes, coarse grids, a judge of four attempts: every step in
        a minute or two."""
        return cls(
            corpus="realistic:6:15",
            scene_objects="2:3",
            scenes=2,
            grid_step=0.02,
            n_angles=6,
            image_size=96,
            judged=2,
            judge=JudgeParams(attempts=4),
        )

    def job(self, scenes: bool) -> JobParams:
        options: dict[str, Any] = {"scene_objects": self.scene_objects, "scenes": self.scenes}
        return JobParams.of(
            grid_step=self.grid_step,
            angles=self.n_angles,
            views=self.n_views,
            image_size=self.image_size,
            target_size=0,
            seed=self.seed,
            shard_size=1,
            fill_in=self.fill_in,
            fill_in_budget=self.fill_in_budget,
            operating_point=self.operating_point,
            evaluator=self.evaluator,
            prepare=experiment_preparation(),
            camera=CameraParams(),
            **(options if scenes else {}),
        )


def bench_scenes(
    params: ScenesParams,
    out: str | Path,
    workers: int | None,
    cache_dir: str | None,
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Annotate the corpus alone and in scenes, judge samples of both, report (JSON-ready)."""
    out = Path(out)
    objects = experiment_corpus(params.corpus, out / "corpora")
    entries = {object_id: entry for object_id, (entry, _) in objects.items()}
    report: dict[str, Any] = {"params": _params_dict(params), "objects": len(entries)}
    # Both jobs find every object prepared: neither pays for the cache the other filled.
    log(f"preparing {len(entries)} objects")
    job = params.job(False)
    cache = Path(cache_dir) if cache_dir else None
    prepared = {
        object_id: prepare_entry(entry, job, cache, sandboxed=False).prepared
        for object_id, entry in entries.items()
    }
    for kind in ("single", "scenes"):
        job = params.job(kind == "scenes")
        log(f"annotating {len(entries)} objects ({kind})")
        started = time.perf_counter()
        run_job(list(entries.values()), out / kind, job, workers, cache_dir=cache_dir)
        wall = time.perf_counter() - started
        log(f"judging the {kind} positives")
        report[kind] = _measure(out / kind, prepared, job, params, cache, wall)
    single, scenes = report["single"], report["scenes"]
    ratio = scenes["cpu_per_labelled_object"] / max(single["cpu_per_labelled_object"], 1e-9)
    report["cpu_ratio"] = ratio
    report["goals"] = {
        "no positive's approach meets a neighbour": scenes["approach_meets_neighbour"] == 0,
        "the judge accepts at least 80 % of positives in scenes": scenes["judge_accepts"] >= 0.8,
        "CPU-seconds per labelled object in a scene at most twice a single object's": ratio <= 2.0,
    }
    return report


def _params_dict(params: ScenesParams) -> dict[str, Any]:
    values = dataclasses.asdict(params)
    values["judge"] = {"attempts": params.judge.attempts}
    return values


def _measure(
    root: Path,
    prepared: dict[str, Any],
    job: JobParams,
    params: ScenesParams,
    cache: Path | None,
    wall: float,
) -> dict[str, Any]:
    dataset = open_dataset(str(root))
    rows = dataset.objects().to_pylist()
    labelled = [r for r in rows if r["status"] == "ok" and r["n_candidates"]]
    cpu = sum(r["cpu_seconds"] or 0.0 for r in rows)
    grasps = [g for g in dataset.grasps().to_pylist() if g["label"] == 1]
    positives = {_key(g): g for g in grasps}  # distinct grasps (a grasp repeats per view)
    scenes = sorted({r["scene_id"] for r in labelled}, key=str)
    rates, meets, outcomes, alone, shifts = [], 0, Counter(), [], []
    for scene in scenes:  # None: the single objects, each alone
        members = [r for r in rows if r["scene_id"] == scene and r["status"] == "ok"]
        chosen = _sample([g for g in positives.values() if g["scene_id"] == scene], params)
        # Each object's surface where it lies, sampled once for the scene's judged grasps.
        surfaces = {r["object_id"]: _surface(r, prepared) for r in members} if scene else {}
        for object_id in sorted({g["object_id"] for g in chosen}):
            target = next(r for r in members if r["object_id"] == object_id)
            others = [r for r in members if r is not target] if scene else []
            judge = _judge(target, others, prepared, job, params, cache)
            shifts.append(judge.settle_shift)
            for grasp in (g for g in chosen if g["object_id"] == object_id):
                rng = object_rng(params.seed, f"bench-scenes-judge:{_key(grasp)}")
                pose = (grasp["x"], grasp["y"], grasp["z"], grasp["phi"])
                rate, seen = judge.success_rate(pose, rng)
                rates.append(rate)
                outcomes.update(seen)
                if scene and params.without_neighbours:
                    bare = _judge(target, [], prepared, job, params, cache)
                    alone.append(bare.success_rate(pose, rng)[0])
                meets += any(
                    in_approach(surfaces[row["object_id"]], grasp, job.gripper).any()
                    for row in others
                )
    accepted = int(judge_labels(np.array(rates), params.judge).sum()) if rates else 0
    extra = {}
    if alone:
        extra["judge_accepts_without_neighbours"] = float(
            judge_labels(np.array(alone), params.judge).mean()
        )
        extra["judge_success_rate_mean"] = float(np.mean(rates))
        extra["judge_success_rate_mean_without_neighbours"] = float(np.mean(alone))
    return {
        **extra,
        "wall_seconds": wall,
        "rows": len(rows),
        "labelled_objects": len(labelled),
        "failed": sum(r["status"] == "failed" for r in rows),
        "cpu_seconds": cpu,
        "cpu_per_labelled_object": cpu / max(len(labelled), 1),
        "positives": len(positives),
        "positives_per_labelled_object": len(positives) / max(len(labelled), 1),
        "judged": len(rates),
        "judge_accepts": accepted / len(rates) if rates else float("nan"),
        "judge_accepts_interval": list(wilson_interval(accepted, len(rates))),
        "confirmed_positives_per_cpu_second": (
            len(positives) * (accepted / len(rates)) / cpu if rates and cpu else float("nan")
        ),
        "approach_meets_neighbour": meets,
        # Every attempt's outcome: where the judged positives fail (OUTCOMES).
        "judge_outcomes": dict(sorted(outcomes.items())),
        # How far each judged object moved while the judge's world settled, before any
        # attempt: where MuJoCo does not hold the pose PyBullet settled.
        "judge_settle_shift_mm": {
            "objects": len(shifts),
            "median": float(np.median(shifts) * 1000) if shifts else float("nan"),
            "over_5_mm": int(np.sum(np.asarray(shifts) > 0.005)),
        },
    }


def _key(grasp: dict[str, Any]) -> tuple:
    return (grasp["scene_id"], grasp["object_id"], grasp["x"], grasp["y"], grasp["z"], grasp["phi"])


def _sample(grasps: list[dict[str, Any]], params: ScenesParams) -> list[dict[str, Any]]:
    """Up to ``params.judged`` of a scene's (or, alone, of the whole dataset's) positives,
    drawn with the seed; alone, ``judged`` per object."""
    if not grasps:
        return []
    if grasps[0]["scene_id"] is None:
        by_object: dict[str, list] = {}
        for g in grasps:
            by_object.setdefault(g["object_id"], []).append(g)
        return [g for group in by_object.values() for g in _sample_of(group, params)]
    return _sample_of(grasps, params)


def _sample_of(grasps: list[dict[str, Any]], params: ScenesParams) -> list[dict[str, Any]]:
    rng = object_rng(params.seed, f"bench-scenes:{grasps[0]['scene_id']}:{grasps[0]['object_id']}")
    order = rng.permutation(len(grasps))[: params.judged]
    return [grasps[i] for i in sorted(order)]


def _placed(row: dict[str, Any], prepared: dict) -> tuple[JudgeObject, np.ndarray]:
    item = prepared[row["object_id"]]
    transform = np.eye(4) if row["scene_pose"] is None else np.reshape(row["scene_pose"], (4, 4))
    return JudgeObject.from_mesh(item.mesh, item.mass, item.com), transform


def _judge(target, others, prepared, job, params, cache) -> Judge:
    """The judge of one object where it lies, among ``others`` (rows of its scene)."""
    obj, transform = _placed(target, prepared)
    neighbours = [_placed(row, prepared) for row in others]
    return Judge(obj, job.gripper, params.judge, cache, neighbours, transform)


def _surface(row: dict[str, Any], prepared: dict) -> np.ndarray:
    _, transform = _placed(row, prepared)
    return surface_samples(prepared[row["object_id"]].mesh.copy().apply_transform(transform))
