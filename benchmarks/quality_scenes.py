"""``gmd bench quality --scenes``: do detectors trained on scenes clear the table better?

The training objects are annotated twice with the quality experiment's dense recipe: one
at a time (the single-object dataset) and in cluttered scenes (``--scene-objects``, each
object in two scenes on average). The same network, from the same initial weights and
batch order, learns from each dataset's hybrid labels (positives painted with their
calibrated quality, negatives explicit): on crops around the object for the single
objects, as the quality experiment trains, and on whole images for the scenes, where the
objects spread over the image. Both then clear the same unseen test scenes
(``gmd.benchmarks.clear_table``) beside two floors that look at the depth alone, and the
report gives objects cleared per attempt with paired sign tests over the scenes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import ray

from gmd.benchmarks.clear_table import (
    CLUTTER_FLOORS,
    ClearTableParams,
    clear_scene,
    outcome_counts,
)
from gmd.benchmarks.quality import check_generated_seeds
from gmd.benchmarks.quality_corpora import experiment_corpus
from gmd.benchmarks.quality_params import NetParams, QualityParams
from gmd.benchmarks.quality_stats import sign_test, wilson_interval
from gmd.benchmarks.quality_training import labelled_grasps, network_inputs, training_target
from gmd.schema.files import atomic_write_json
from gmd.schema.reader import open_dataset
from gmd.services.coordinator import run_job
from gmd.services.raytasks import init_ray
from gmd.workers.meshes import MeshRejected
from gmd.workers.objects import prepare_entry
from gmd.workers.scene_draws import SceneDraw, draw_scene_entries

# The trained detectors, by what they learnt from; the floors follow them.
DETECTORS = ("scenes", "single")
# The test scenes' draws are apart from the training scenes' (the job's seed).
TEST_SEED = 1000


def bench_quality_scenes(
    params: QualityParams,
    clear: ClearTableParams,
    out_dir: str | Path,
    workers: int | None = None,
    cache_dir: str | None = None,
    log: Callable[[str], None] = lambda message: None,
) -> dict[str, Any]:
    """Run the clutter experiment; write ``quality-scenes.json`` into ``out_dir``.

    The datasets go to ``out_dir/dataset-single`` and ``out_dir/dataset-scenes`` and are
    reused by a rerun with the same parameters.

    Raises
    ------
    ValueError
        without a test corpus (the test scenes are drawn from it), or for the corpora the
        quality experiment refuses
    """
    if not params.test_corpus:
        raise ValueError("the clutter test draws its scenes from a test corpus: give one")
    check_generated_seeds(params)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    seconds: dict[str, float] = {}
    train = experiment_corpus(params.train_corpus, out_dir / "corpora")
    test = experiment_corpus(params.test_corpus, out_dir / "corpora")
    shared = sorted(set(train) & set(test))
    if shared:
        raise ValueError(f"objects in both the training and the test corpus: {shared[:5]}")
    train_entries = [entry for entry, _ in train.values()]
    low, high = clear.scene_range
    scenes = clear.train_scenes or math.ceil(2 * len(train_entries) / ((low + high) / 2))
    jobs = {
        "single": params.job_params(),
        "scenes": params.job_params(scene_objects=clear.scene_objects, scenes=scenes),
    }
    datasets, annotation = {}, {}
    for kind, job in jobs.items():
        log(f"annotating {len(train_entries)} training objects ({kind})")
        mark = time.perf_counter()
        root = out_dir / f"dataset-{kind}"
        run_job(train_entries, root, job, workers, cache_dir=cache_dir)
        seconds[f"annotate_{kind}"] = time.perf_counter() - mark
        datasets[kind] = open_dataset(str(root))
        annotation[kind] = _annotation(datasets[kind])

    test_entries, unusable = _usable(test, jobs["single"], cache_dir)
    init_ray(workers, None)
    runs = []
    for seed in params.seeds:
        net = dataclasses.replace(params.net, seed=seed)
        models, training = {}, {}
        for kind in DETECTORS:
            # Single objects train on crops around the object, scenes on whole images.
            shape = dataclasses.replace(net, crop=net.crop if kind == "single" else 0)
            log(f"seed {seed}: training on the {kind} dataset")
            mark = time.perf_counter()
            models[kind], training[kind] = train_detector(datasets[kind], shape, params.image_size)
            training[kind]["seconds"] = time.perf_counter() - mark
        jaw_px = training["single"]["jaw_px"]
        draws = [
            SceneDraw(i, tuple(draw_scene_entries(test_entries, i, TEST_SEED + seed, (low, high))))
            for i in range(clear.test_scenes)
        ]
        log(f"seed {seed}: clearing {len(draws)} test scenes")
        mark = time.perf_counter()
        task = ray.remote(num_cpus=1)(clear_scene)
        job, models_ref = jobs["single"], ray.put(models)
        refs = [
            task.remote(
                draw,
                job,
                params.judge,
                cache_dir,
                models_ref,
                net,
                jaw_px,
                TEST_SEED + seed,
                clear.attempts_per_object,
                clear.on_objects,
            )
            for draw in draws
        ]
        rows = [{**row, "seed": seed} for row in ray.get(refs)]
        runs.append({"seed": seed, "training": training, "scenes": rows})
        seconds[f"clear_seed_{seed}"] = time.perf_counter() - mark
    rows = [row for run in runs for row in run["scenes"]]
    names = [*DETECTORS, *CLUTTER_FLOORS]
    summary = summarise_clearing(rows, names)
    seconds["total"] = time.perf_counter() - started
    report = {
        "benchmark": "quality-scenes",
        "params": dataclasses.asdict(params),
        "clear_table": dataclasses.asdict(clear),
        "train_objects": len(train_entries),
        "test_objects": len(test_entries),
        "unusable_test_objects": unusable,
        "annotation": annotation,
        "training": {
            kind: {
                key: float(np.mean([run["training"][kind][key] for run in runs]))
                for key in ("images", "images_with_positives", "positive_share", "seconds")
            }
            for kind in DETECTORS
        },
        "clearing": summary,
        "outcomes": outcome_counts(rows, names),
        "goals": clearing_goals(summary),
        "runs": runs,
        "seconds": seconds,
    }
    atomic_write_json(out_dir / "quality-scenes.json", report)
    return report


def train_detector(dataset, net: NetParams, image_size: int) -> tuple[Any, dict[str, Any]]:
    """A network trained on every image of ``dataset`` and its hybrid labels (the job's,
    positives painted with their calibrated quality), cropped by ``net.crop`` around the
    objects' pixels (0: the whole image), as the quality experiment trains its own."""
    from gmd.benchmarks.grasp_net import train_network

    inputs, origins = network_inputs(dataset, None, net)
    grasps = labelled_grasps(dataset, None, None, "hybrid")
    pairs = zip(grasps, origins, strict=True)
    targets = np.stack([training_target(g, origin, image_size, net) for g, origin in pairs])
    model, losses = train_network(inputs, targets, net)
    labels = np.concatenate([g.labels for g in grasps])
    return model, {
        "images": len(inputs),
        "images_with_positives": sum(bool(g.labels.any()) for g in grasps),
        "positive_share": float(labels.mean()) if len(labels) else 0.0,
        "loss_first_epoch": losses[0],
        "loss_last_epoch": losses[-1],
        "jaw_px": float(np.median(np.concatenate([g.jaw for g in grasps]))),
    }


def summarise_clearing(rows: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """Per name: objects cleared, attempts, cleared per attempt (a 95 % Wilson interval over
    attempts, too narrow where one scene's attempts go together) and scenes cleared whole;
    per pair (a detector against any name after it), the scenes where one cleared more per
    attempt than the other, and the exact sign test."""
    rates = {}
    per_scene = {}
    for name in names:
        cleared = sum(row[name]["cleared"] for row in rows)
        attempts = sum(row[name]["attempts"] for row in rows)
        low, high = wilson_interval(cleared, attempts)
        per_scene[name] = np.array(
            [row[name]["cleared"] / max(row[name]["attempts"], 1) for row in rows]
        )
        rates[name] = {
            "cleared": cleared,
            "objects": sum(row["objects"] for row in rows),
            "attempts": attempts,
            "cleared_per_attempt": cleared / attempts if attempts else 0.0,
            "interval_95": [low, high],
            "scenes_cleared": sum(row[name]["cleared"] == row["objects"] for row in rows),
        }
    paired = {}
    for i, first in enumerate(n for n in names if n in DETECTORS):
        for second in names[i + 1 :]:
            a, b = per_scene[first], per_scene[second]
            wins, losses = int((a > b).sum()), int((a < b).sum())
            paired[f"{first} vs {second}"] = {
                "wins": wins,
                "losses": losses,
                "sign_test_p": sign_test(wins, losses),
            }
    return {"scenes": len(rows), "rates": rates, "paired": paired}


def clearing_goals(summary: dict[str, Any]) -> dict[str, bool]:
    """Issue 34's goals for the clutter test, fixed before any run."""
    rate = {name: r["cleared_per_attempt"] for name, r in summary["rates"].items()}
    versus = summary["paired"]["scenes vs single"]
    return {
        "scene-trained clears more objects per attempt than single-trained (p < 0.05)": bool(
            rate["scenes"] > rate["single"] and versus["sign_test_p"] < 0.05
        ),
        "scene-trained beats the centroid floor by 10 points": bool(
            rate["scenes"] >= rate["centroid"] + 0.10
        ),
    }


def _annotation(dataset) -> dict[str, Any]:
    objects = dataset.objects()
    grasps = dataset.grasps()
    return {
        "object_rows": objects.num_rows,
        "failed": int(pc.sum(pc.equal(objects["status"], "failed")).as_py() or 0),
        "cpu_seconds": float(pc.sum(objects["cpu_seconds"]).as_py() or 0.0),
        "grasp_rows": grasps.num_rows,
        "positive_rows": int(pc.sum(grasps["label"]).as_py() or 0),
    }


def _usable(test: dict, job, cache_dir: str | None) -> tuple[list, list[dict[str, str]]]:
    """The test objects that prepare (a scene with one that does not could not be built),
    and those that did not, with why."""
    usable, unusable = [], []
    cache = Path(cache_dir) if cache_dir else None
    for object_id, (entry, _) in test.items():
        try:
            prepare_entry(entry, job, cache, sandboxed=False)
            usable.append(entry)
        except MeshRejected as error:
            unusable.append({"object_id": object_id, "error": str(error)})
    return usable, unusable
