"""One run of the quality experiment: a network trained on each policy's labels of the
training objects (``gmd.benchmarks.grasp_net``), then tested on the unseen ones by the
rectangle metric against every policy's labels and by simulated grasps in both domains."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pyarrow as pa

from gmd.benchmarks.quality_domains import simulated_attempts, summarise_attempts
from gmd.benchmarks.quality_params import QualityParams
from gmd.benchmarks.quality_policies import POLICIES
from gmd.schema.evaluation import jaccard_accuracy
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.loader import GraspImageDataset, grasp_targets
from gmd.workers.corpus import CorpusEntry


def one_run(
    params: QualityParams,
    seed: int,
    split: dict[str, list[str]],
    dataset,
    entries: dict[str, CorpusEntry],
    groups: dict[str, str],
    labellers: dict[str, Callable[[pa.Table], np.ndarray]],
    cache_dir: str | None,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """One run: a network trained on each of ``params.trained``'s labels of the split's
    training objects, both tests run on its test objects."""
    # The network needs PyTorch, an optional extra: imported where it is used.
    from gmd.benchmarks.grasp_net import (
        network_input,
        predict_maps,
        target_array,
        top_grasp,
        train_network,
    )

    if not split["train"] or not split["test"]:
        raise RuntimeError(
            f"{len(split['train'])} training and {len(split['test'])} test objects annotated: "
            "the experiment needs both"
        )
    net_params = dataclasses.replace(params.net, seed=seed)
    images = {name: GraspImageDataset(dataset, split[name]) for name in ("train", "test")}
    inputs = {
        name: np.stack(
            [network_input(images[name][i]["depth"], net_params) for i in range(len(images[name]))]
        )
        for name in images
    }
    shape = (params.image_size, params.image_size)
    labelled = {
        name: {policy: _relabelled(dataset, split[name], labellers[policy]) for policy in POLICIES}
        for name in images
    }
    # The jaw is every grasp's, whatever its label: any policy's rows give it.
    jaw_px = float(np.median(np.concatenate([g.jaw for g in labelled["train"]["hybrid"]])))

    models, training = {}, {}
    for policy in params.trained:
        grasps = labelled["train"][policy]
        targets = np.stack([target_array(grasp_targets(g, shape), net_params) for g in grasps])
        log(f"training on {policy} labels: {len(targets)} images, {net_params.epochs} epochs")
        mark = time.perf_counter()
        models[policy], losses = train_network(inputs["train"], targets, net_params)
        positives = np.concatenate([g.labels for g in grasps])
        training[policy] = {
            "seconds": time.perf_counter() - mark,
            "loss_first_epoch": losses[0],
            "loss_last_epoch": losses[-1],
            "positive_share": float(positives.mean()) if len(positives) else 0.0,
            "images_with_positives": int(sum(bool(g.labels.any()) for g in grasps)),
        }

    log("rectangle metric on the unseen objects")
    predicted_maps = {p: predict_maps(models[p], inputs["test"]) for p in params.trained}
    predictions = {
        p: [top_grasp(m, net_params, jaw_px) for m in predicted_maps[p]] for p in params.trained
    }
    jaccard = {
        model: {
            labels: jaccard_accuracy(predictions[model], labelled["test"][labels])
            for labels in POLICIES
        }
        for model in params.trained
    }

    log(f"simulated grasps: {len(split['test'])} objects x {params.poses} poses x 2 domains")
    mark = time.perf_counter()
    attempts = simulated_attempts(params, seed, split["test"], entries, models, jaw_px, cache_dir)
    for attempt in attempts:
        attempt["group"] = groups.get(attempt["object_id"], "?")
    return {
        "seed": seed,
        "train_objects": split["train"],
        "test_objects": split["test"],
        "training": training,
        "jaccard": jaccard,
        "test_images": len(images["test"]),
        "test_images_with_positives": {
            p: int(sum(bool(g.labels.any()) for g in labelled["test"][p])) for p in POLICIES
        },
        "simulated": summarise_attempts(attempts),
        "attempts": attempts,
        "seconds_simulate": time.perf_counter() - mark,
    }


def _relabelled(dataset, objects: list[str], labeller) -> list[PlanarGrasps]:
    images = GraspImageDataset(dataset, objects, labeller=labeller)
    return [images[i]["grasps"] for i in range(len(images))]
