"""The quality experiment's label policies (``hybrid``, ``hybrid_job``, ``epsilon``,
``sim_success``) and their labels of the annotated grasps: robust ε and its threshold against
the shipped reference set, the factory-default job's positives, and what each job cost."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pybullet_data

from gmd.evaluator.expert_set import default_reference_path
from gmd.evaluator.training import best_roc_threshold
from gmd.workers.corpus import CorpusEntry
from gmd.workers.objects import grasps_metrics
from gmd.workers.params import JobParams

# Every label policy: the label-level comparison covers them all.
POLICIES = ("hybrid", "hybrid_job", "epsilon", "sim_success")
# The networks trained by default: the paper's three policies (Table 3).
PAPER_POLICIES = ("hybrid", "epsilon", "sim_success")


def epsilon_threshold() -> dict[str, Any]:
    """Robust ε's best ROC point (Youden's J) against the shipped reference set's labels.

    The reference set holds every metric of its grasps, robust ε among them; it is computed
    here (as for the job's grasps, with the default job parameters the set was built with)
    only for rows where it is missing.
    """
    table = pq.read_table(default_reference_path())
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    sources = table.column("source").to_pylist()
    poses = np.column_stack([table.column(k).to_numpy() for k in ("x", "y", "z", "phi")])
    values = table.column("robust_epsilon").to_numpy(zero_copy_only=False).astype(np.float64)
    for object_id in dict.fromkeys(objects[np.isnan(values)]):
        rows = np.flatnonzero(objects == object_id)
        entry = _reference_entry(object_id, sources[rows[0]])
        store = grasps_metrics(entry, JobParams(), poses[rows, :3], poses[rows, 3])
        values[rows] = store.metric("robust_epsilon")
    labels = table.column("label").to_numpy()
    threshold = best_roc_threshold(labels, values)
    chosen = values >= threshold
    return {
        "threshold": threshold,
        "reference_grasps": len(labels),
        "true_positive_rate": float(chosen[labels == 1].mean()),
        "false_positive_rate": float(chosen[labels == 0].mean()),
    }


def _reference_entry(object_id: str, source: str) -> CorpusEntry:
    # The set records where its meshes were on the machine that built it: find the same
    # file in this machine's pybullet_data.

    local = Path(pybullet_data.getDataPath()) / object_id
    return CorpusEntry(object_id, str(local if local.exists() else source))


def robust_epsilons(
    dataset, entries: dict[str, CorpusEntry], params: JobParams
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Robust ε of every annotated grasp of the dataset.

    Returns
    -------
    epsilons : object_id to (candidate ids, sorted, (k,) int64; their robust ε, (k,) float64)
    """
    table = dataset.grasps().select(["object_id", "candidate_id", "x", "y", "z", "phi"])
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    candidates = table.column("candidate_id").to_numpy()
    poses = np.column_stack([table.column(k).to_numpy() for k in ("x", "y", "z", "phi")])
    epsilons = {}
    for object_id in dict.fromkeys(objects):
        rows = np.flatnonzero(objects == object_id)
        ids, first = np.unique(candidates[rows], return_index=True)
        chosen = rows[first]
        store = grasps_metrics(entries[object_id], params, poses[chosen, :3], poses[chosen, 3])
        epsilons[object_id] = (ids, store.metric("robust_epsilon"))
    return epsilons


def job_positives(dataset, job_dataset) -> dict[str, np.ndarray]:
    """Per object, the sorted candidate ids the factory-default job labels positive.

    Raises
    ------
    RuntimeError
        when a grasp the second job kept is not the annotation job's grasp of the same
        candidate id (another pose): the two jobs must sample the same candidates.
    """
    columns = ["object_id", "candidate_id", "x", "y", "z", "phi", "label"]
    full = dataset.grasps().select(columns[:-1])
    pose_of = {
        (o, c): p
        for o, c, *p in zip(*(full.column(k).to_pylist() for k in columns[:-1]), strict=True)
    }
    kept = job_dataset.grasps().select(columns)
    positives: dict[str, list[int]] = {}
    for o, c, *pose, label in zip(*(kept.column(k).to_pylist() for k in columns), strict=True):
        known = pose_of.get((o, c))
        if known is None or not np.allclose(known, pose, atol=1e-9):
            raise RuntimeError(
                f"the factory-default job's grasp {c} of {o} is not the annotation job's "
                f"({known} against {pose}): the two jobs sampled other candidates"
            )
        if label == 1:
            positives.setdefault(o, []).append(c)
    return {o: np.unique(np.asarray(ids, np.int64)) for o, ids in positives.items()}


def job_costs(dataset) -> dict[str, Any]:
    """A job's physics and CPU, summed over its annotated objects."""
    table = dataset.objects()
    table = table.filter(pc.equal(table["status"], "ok"))

    def total(column: str) -> float:
        return float(pc.sum(table[column]).as_py() or 0)

    return {
        "objects": table.num_rows,
        "trials": int(total("n_trials")),
        "cpu_seconds": total("cpu_seconds"),
        "filled_in": int(total("n_filled_in")),
        "unlabelled": int(total("n_unlabelled")),
        "positives": int(total("n_positive")),
    }


def label_overlap(labels: dict[str, np.ndarray]) -> dict[str, int]:
    """How the factory-default job's positives sit among the full protocol's, grasp by grasp."""
    full, job = labels["hybrid"] == 1, labels["hybrid_job"] == 1
    return {
        "both": int((full & job).sum()),
        "full_only": int((full & ~job).sum()),
        "job_only": int((job & ~full).sum()),
        "grasps": len(full),
    }


def policy_labellers(
    epsilons: dict[str, tuple[np.ndarray, np.ndarray]],
    threshold: float,
    job_positive_ids: dict[str, np.ndarray],
) -> dict[str, Callable[[pa.Table], np.ndarray]]:
    """Each policy as a ``GraspImageDataset`` labeller of one image's grasp rows."""

    def hybrid(rows: pa.Table) -> np.ndarray:
        return rows.column("label").to_numpy()

    def hybrid_job(rows: pa.Table) -> np.ndarray:
        objects = np.asarray(rows.column("object_id").to_pylist(), object)
        candidates = rows.column("candidate_id").to_numpy()
        labels = np.zeros(len(rows), np.int8)
        for object_id in set(objects):
            mine = objects == object_id
            positive = job_positive_ids.get(object_id, np.zeros(0, np.int64))
            labels[mine] = np.isin(candidates[mine], positive)
        return labels

    def epsilon(rows: pa.Table) -> np.ndarray:
        objects = np.asarray(rows.column("object_id").to_pylist(), object)
        candidates = rows.column("candidate_id").to_numpy()
        labels = np.zeros(len(rows), np.int8)
        for object_id in set(objects):  # one object per image
            mine = objects == object_id
            ids, values = epsilons[object_id]
            labels[mine] = values[np.searchsorted(ids, candidates[mine])] >= threshold
        return labels

    def sim_success(rows: pa.Table) -> np.ndarray:
        success = rows.column("sim_success").to_numpy(zero_copy_only=False)
        return (np.nan_to_num(success.astype(np.float64)) == 1).astype(np.int8)

    return {
        "hybrid": hybrid,
        "hybrid_job": hybrid_job,
        "epsilon": epsilon,
        "sim_success": sim_success,
    }


def distinct_grasps(
    dataset, labellers: dict[str, Callable[[pa.Table], np.ndarray]]
) -> dict[str, Any]:
    """Every distinct annotated grasp once, with its pose and each policy's label.

    Returns
    -------
    grasps : ``object_id`` (n,) object, ``candidate_id`` (n,) int64, ``pose`` (n, 4) float64
        (x, y, z, phi in the object's prepared pose), ``labels`` policy to (n,) int8
    """
    table = dataset.grasps().select(
        ["object_id", "candidate_id", "x", "y", "z", "phi", "label", "sim_success"]
    )
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    candidates = table.column("candidate_id").to_numpy()
    keys = np.char.add(objects.astype(str), np.char.add("#", candidates.astype(str)))
    _, first = np.unique(keys, return_index=True)
    first = np.sort(first)
    rows = table.take(pa.array(first))
    labels = {name: labeller(rows) for name, labeller in labellers.items()}
    return {
        "object_id": objects[first],
        "candidate_id": candidates[first],
        "pose": np.column_stack([rows.column(k).to_numpy() for k in ("x", "y", "z", "phi")]),
        "labels": {name: np.asarray(v, np.int8) for name, v in labels.items()},
    }
