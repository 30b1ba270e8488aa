"""``gmd bench approach DATASET``: would a top-down hand reach a dataset's positives?

For every distinct positive grasp of a dataset, the open hand is swept straight down from
above the object's top to the grasp pose (as the trials now approach) and the audit counts
the grasps where a finger or the palm touches the object on the way: grasps no real
top-down gripper could make. It also reports the invalid trials and positives per object.

It reads the Parquet files directly, not through ``open_dataset``, so datasets written
before issue 16 (schema 1.x) can be audited too; objects are prepared with today's
preparation (the same geometry: the resting pose does not depend on the mass).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as pads

from gmd.workers.corpus import CorpusEntry, demo_corpus
from gmd.workers.gripper import GripperSpec
from gmd.workers.job import JobSpec
from gmd.workers.objects import load_and_prepare
from gmd.workers.params import JobParams
from gmd.workers.physics import world_for
from gmd.workers.trials import TrialParams


def _entries(objects) -> dict[str, CorpusEntry]:
    """Object id to corpus entry: the demo's own files, else the recorded source."""
    demo = {entry.object_id: entry for entry in demo_corpus()}
    found = {}
    for object_id, source in zip(
        objects.column("object_id").to_pylist(), objects.column("source").to_pylist(), strict=True
    ):
        if object_id in demo:
            found[object_id] = demo[object_id]
        elif source and Path(source).exists():
            found[object_id] = CorpusEntry(object_id, source)
    return found


def bench_approach(dataset: str | Path, cache_dir: Path | None = None) -> dict[str, Any]:
    """The audit of one dataset (see the module docstring).

    Returns
    -------
    report : dict with, per object and in all, distinct positives, those whose descent
        touches the object, trials and invalid trials, and the median positives per object
    """
    root = Path(dataset)
    manifest = json.loads((root / "manifest.json").read_text())
    try:
        params = JobParams.from_dict(manifest["job"]["params"])
    except (KeyError, ValueError):  # a dataset of another version: its gripper at least
        gripper = GripperSpec.from_dict(manifest.get("gripper", {}))
        params = JobParams(JobSpec.parse({"gripper": gripper.name}), gripper=gripper)
    grasps = pads.dataset(sorted(root.glob("shards/*/grasps.parquet"))).to_table(
        columns=["object_id", "x", "y", "z", "phi", "label"]
    )
    objects = pads.dataset(sorted(root.glob("shards/*/objects.parquet"))).to_table()
    entries = _entries(objects)
    trial = TrialParams()
    per_object, touched_total, positives_total = {}, 0, 0
    object_ids = np.asarray(grasps.column("object_id").to_pylist(), object)
    labels = grasps.column("label").to_numpy()
    poses = np.column_stack([grasps.column(k).to_numpy() for k in ("x", "y", "z", "phi")])
    for object_id in dict.fromkeys(object_ids[labels == 1]):
        if object_id not in entries:
            continue
        rows = np.flatnonzero((object_ids == object_id) & (labels == 1))
        distinct = np.unique(np.round(poses[rows], 6), axis=0)
        prepared = load_and_prepare(entries[object_id].path, params, cache_dir).prepared
        world = world_for(params.gripper)
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        touched = 0
        for x, y, z, phi in distinct:
            touched += world.approach_touches(np.array([x, y, z]), phi, trial)
        per_object[object_id] = {"positives": len(distinct), "touched_on_descent": touched}
        touched_total += touched
        positives_total += len(distinct)
    columns = set(objects.column_names)
    trials = int(np.nansum(objects.column("n_trials").to_numpy(zero_copy_only=False)))
    invalid = (
        int(np.nansum(objects.column("n_invalid_trials").to_numpy(zero_copy_only=False)))
        if "n_invalid_trials" in columns
        else None
    )
    ok = objects.filter(pads.field("status") == "ok") if "status" in columns else objects
    return {
        "dataset": str(root),
        "schema_version": manifest.get("schema_version"),
        "objects": per_object,
        "distinct_positives": positives_total,
        "touched_on_descent": touched_total,
        "touched_share": touched_total / positives_total if positives_total else None,
        "trials": trials,
        "invalid_trials": invalid,
        "invalid_share": invalid / trials if invalid is not None and trials else None,
        "positives_per_object_median": float(
            np.median(ok.column("n_positive").to_numpy(zero_copy_only=False))
        ),
    }
