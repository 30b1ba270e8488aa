"""``gmd bench metrics``: seconds per candidate of every metric group, the evaluator's cost
model (``evaluator/group_costs.json``), and the batched ε against qhull."""

from __future__ import annotations

import datetime
import time
from typing import Any

import numpy as np

from gmd.benchmarks import machine
from gmd.schema.metrics import GROUP_SPECS, POSTERIORI_GROUPS
from gmd.workers.contacts import ray_backend
from gmd.workers.corpus import demo_corpus
from gmd.workers.metrics import MetricStore
from gmd.workers.objects import object_metrics
from gmd.workers.params import JobParams
from gmd.workers.wrench import epsilon_by_hull, primitive_wrenches, wrench_metrics

# Candidates timed per object for each posteriori group (each is a full PyBullet trial or
# more); the priori groups are timed over every candidate.
POSTERIORI_SAMPLE = {"trial": 40, "shake": 20, "robust_trials": 8, "contrastive": 8}


def bench_metrics(n_objects: int = 3, seed: int = 0) -> dict[str, Any]:
    """Seconds per candidate of each metric group on demo objects at the paper's density.

    Each group is timed alone: the groups it needs are computed first and not counted. Also
    times the batched epsilon against one qhull call per grasp on the same candidates.
    """
    params = JobParams.of(seed=seed)
    gripper = params.gripper
    rng = np.random.default_rng(seed)
    rows, backend = [], None
    eps_batched = eps_hull = 0.0
    eps_grasps = 0
    for entry in demo_corpus()[:n_objects]:
        found = object_metrics(entry, params, None, sandboxed=False)
        prepared, sampled, grasps = found.prepared, found.sampled, found.candidates
        backend = ray_backend(prepared.mesh)
        # A store of its own, without the contacts found while centring: every group,
        # contacts included, is timed here.
        context = found.store.context
        store = MetricStore(context)
        found = None
        costs = {}
        for group in GROUP_SPECS:
            if group in (*POSTERIORI_GROUPS, "contrastive"):
                pool = found if found is not None and len(found) else np.arange(len(grasps))
                size = min(POSTERIORI_SAMPLE[group], len(pool))
                indices = np.sort(rng.choice(pool, size=size, replace=False))
            else:
                indices = np.arange(len(grasps))
            for required in GROUP_SPECS[group].requires:
                store.compute(required, indices)
            before = store.seconds[group]
            computed = store.compute(group, indices)
            costs[group] = (store.seconds[group] - before) / max(len(computed), 1)
            if group == "contacts":
                # Trials are timed on grasps with contacts, where they do real work.
                found = np.flatnonzero(store.values["contact_found"] == 1)
        # Epsilon both ways on the same grasps with contacts (at most 2000 for the loop).
        sample = found[:2000]
        closure = store.aux["force_closure"][sample] == 1
        points, normals = store.points[sample], -store.normals[sample]
        started = time.perf_counter()
        wrench_metrics(points, normals, closure, prepared.com, context.radius, gripper.friction)
        eps_batched += time.perf_counter() - started
        _, wrenches = primitive_wrenches(
            points, normals, prepared.com, context.radius, gripper.friction
        )
        started = time.perf_counter()
        for w in wrenches:
            epsilon_by_hull(w)
        eps_hull += time.perf_counter() - started
        eps_grasps += len(sample)
        rows.append(
            {
                "object": entry.object_id,
                "candidates": len(sampled),
                "grasps": len(grasps),
                "with_contacts": len(found),
                "convex_parts": prepared.convex_parts,
                "seconds_per_candidate": costs,
            }
        )
    groups = {}
    for group in GROUP_SPECS:
        values = [row["seconds_per_candidate"][group] for row in rows]
        groups[group] = {"median": float(np.median(values)), "range": [min(values), max(values)]}
    return {
        "benchmark": "metrics",
        "date": datetime.date.today().isoformat(),
        "command": f"gmd bench metrics --objects {n_objects} --seed {seed}",
        "machine": machine(),
        "ray_backend": backend,
        "objects": rows,
        "groups": groups,
        "epsilon": {
            "grasps": eps_grasps,
            "batched_s_per_grasp": eps_batched / max(eps_grasps, 1),
            "hull_s_per_grasp": eps_hull / max(eps_grasps, 1),
            "speedup": eps_hull / eps_batched if eps_batched else None,
        },
    }
