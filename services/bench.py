"""``gmd bench``: measured speeds, printed as JSON. Quote medians measured side by side."""

from __future__ import annotations

import platform
import time
from typing import Any

import numpy as np


def bench_trials(n_objects: int = 3, max_trials: int = 200, seed: int = 0) -> dict[str, Any]:
    """Per-core speed of the contacts group and the nominal PyBullet trial on demo objects.

    Runs in this process on one core: prepares each object (cached), samples at the paper's
    density, times ``compute_contacts`` over all candidates and ``run_trials`` over up to
    ``max_trials`` force-closure grasps drawn with ``seed``.
    """
    from gmd.workers.contacts import centre_on_contacts, compute_contacts, ray_backend
    from gmd.workers.corpus import demo_corpus
    from gmd.workers.gripper import GripperSpec
    from gmd.workers.meshes import load_mesh
    from gmd.workers.physics import world_for
    from gmd.workers.preparation import prepare_object
    from gmd.workers.sampling import sample_candidates

    gripper = GripperSpec()
    rng = np.random.default_rng(seed)
    rows = []
    backend = None
    for entry in demo_corpus()[:n_objects]:
        prepared = prepare_object(load_mesh(entry.path), gripper)
        sampled = sample_candidates(prepared.mesh.bounds, gripper.max_opening)
        backend = ray_backend(prepared.mesh)
        started = time.perf_counter()
        contacts = compute_contacts(prepared.mesh, sampled, gripper)
        grasps, contacts, _ = centre_on_contacts(prepared.mesh, sampled, contacts, gripper)
        contact_seconds = time.perf_counter() - started
        closure = np.flatnonzero(contacts.metrics["force_closure"] == 1)
        chosen = rng.choice(closure, size=min(max_trials, len(closure)), replace=False)
        world = world_for(gripper)
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        started = time.perf_counter()
        world.run_trials(grasps.centers[chosen], grasps.phis[chosen])
        trial_seconds = time.perf_counter() - started
        rows.append(
            {
                "object": entry.object_id,
                "candidates": len(sampled),
                "grasps_after_centring": len(grasps),
                "in_force_closure": len(closure),
                "convex_parts": prepared.convex_parts,
                "contacts_candidates_per_s": len(sampled) / contact_seconds,
                "trials_timed": len(chosen),
                "trials_per_s": len(chosen) / trial_seconds if len(chosen) else None,
            }
        )
    trial_rates = [r["trials_per_s"] for r in rows if r["trials_per_s"]]
    return {
        "benchmark": "trials",
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "ray_backend": backend,
        "objects": rows,
        "trials_per_s_per_core_median": float(np.median(trial_rates)) if trial_rates else None,
        "trials_per_s_per_core_range": [min(trial_rates), max(trial_rates)]
        if trial_rates
        else None,
        "candidates_per_object_median": float(np.median([r["candidates"] for r in rows])),
        "contacts_candidates_per_s_median": float(
            np.median([r["contacts_candidates_per_s"] for r in rows])
        ),
    }
