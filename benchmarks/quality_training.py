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
from gmd.benchmarks.quality_params import NetParams, QualityParams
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
    from gmd.benchmarks.grasp_net import predict_maps, top_grasps, train_network

    if not split["train"] or not split["test"]:
        raise RuntimeError(
            f"{len(split['train'])} training and {len(split['test'])} test objects annotated: "
            "the experiment needs both"
        )
    net_params = dataclasses.replace(params.net, seed=seed)
    # Every policy labels the same images, cropped alike: the crops are made once.
    inputs, origins = {}, {}
    for name in ("train", "test"):
        inputs[name], origins[name] = network_inputs(dataset, split[name], net_params)
    labelled = {
        name: {
            policy: labelled_grasps(dataset, split[name], labellers[policy], policy)
            for policy in POLICIES
        }
        for name in ("train", "test")
    }
    # The jaw is every grasp's, whatever its label: any policy's rows give it.
    train_grasps = labelled["train"]["hybrid"]
    jaw_px = float(np.median(np.concatenate([g.jaw for g in train_grasps])))

    models, training = {}, {}
    for policy in params.trained:
        grasps_of = labelled["train"][policy]
        pairs = zip(grasps_of, origins["train"], strict=True)
        targets = np.stack(
            [training_target(g, origin, params.image_size, net_params) for g, origin in pairs]
        )
        log(
            f"training on {policy} labels: {len(targets)} crops of {targets.shape[-1]} px, "
            f"{net_params.epochs} epochs"
        )
        mark = time.perf_counter()
        models[policy], losses = train_network(inputs["train"], targets, net_params)
        positives = np.concatenate([g.labels for g in grasps_of])
        training[policy] = {
            "seconds": time.perf_counter() - mark,
            "loss_first_epoch": losses[0],
            "loss_last_epoch": losses[-1],
            "positive_share": float(positives.mean()) if len(positives) else 0.0,
            "images_with_positives": int(sum(bool(g.labels.any()) for g in grasps_of)),
        }

    log("rectangle metric on the unseen objects")
    predictions = {}
    for policy in params.trained:
        maps = predict_maps(models[policy], inputs["test"])
        predictions[policy] = [
            _uncropped(top_grasps(m, net_params, jaw_px), origin)
            for m, origin in zip(maps, origins["test"], strict=True)
        ]
    jaccard = {
        model: {
            labels: jaccard_accuracy(predictions[model], labelled["test"][labels])
            for labels in POLICIES
        }
        for model in params.trained
    }

    log(
        f"simulated grasps: {len(split['test'])} objects x {params.poses} poses x "
        f"{params.top_k} grasps x 2 domains"
    )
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
        "test_images": len(inputs["test"]),
        "test_images_with_positives": {
            p: int(sum(bool(g.labels.any()) for g in labelled["test"][p])) for p in POLICIES
        },
        "simulated": summarise_attempts(attempts),
        "attempts": attempts,
        "seconds_simulate": time.perf_counter() - mark,
    }


def network_inputs(
    dataset, objects: list[str] | None, net: NetParams
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The objects' images as network inputs, cropped around the object, and each crop's
    origin (row, column) in the whole image."""
    from gmd.benchmarks.grasp_net import crop_origin, cropped, network_input

    images = GraspImageDataset(dataset, objects)
    inputs, origins = [], []
    for i in range(len(images)):
        item = images[i]
        origin = crop_origin(item["depth"], item["intrinsics"], item["extrinsics"], net.crop)
        inputs.append(network_input(cropped(item["depth"], origin, net.crop), net))
        origins.append(origin)
    return np.stack(inputs), origins


def labelled_grasps(
    dataset, objects: list[str] | None, labeller, policy: str
) -> list[PlanarGrasps]:
    """The objects' images' grasps (whole-image pixels) as one policy labels them, in the
    images' order. The two hybrid policies' positives carry the job's calibrated quality, a
    graded target; the single-metric rules' are 1."""
    graded = "quality" if policy.startswith("hybrid") else None
    images = GraspImageDataset(dataset, objects, labeller=labeller, quality_column=graded)
    return [images[i]["grasps"] for i in range(len(images))]


def training_target(
    grasps: PlanarGrasps, origin: tuple[int, int], image_size: int, net: NetParams
) -> np.ndarray:
    """One image's training target, painted on the whole image and then cropped."""
    from gmd.benchmarks.grasp_net import cropped, target_array

    shape = (image_size, image_size)
    return cropped(target_array(grasp_targets(grasps, shape), net), origin, net.crop)


def _uncropped(grasps: PlanarGrasps, origin: tuple[int, int]) -> PlanarGrasps:
    """Grasps found in a crop, in the whole image's pixels."""
    top, left = origin
    return PlanarGrasps.from_arrays(
        grasps.center[:, 0] + left,
        grasps.center[:, 1] + top,
        grasps.angle,
        grasps.width,
        grasps.jaw,
        quality=grasps.quality,
    )
