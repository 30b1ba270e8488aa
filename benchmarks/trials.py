"""``gmd bench trials``: per-core speed of the contacts group and of PyBullet trials."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from gmd.benchmarks import machine
from gmd.workers.contacts import ray_backend
from gmd.workers.corpus import demo_corpus
from gmd.workers.objects import object_metrics
from gmd.workers.params import JobParams
from gmd.workers.physics import PhysicsWorld, world_for
from gmd.workers.time_limits import StageTimes
from gmd.workers.trials import TrialParams

RAW_STEPS = 2000
# Simulation steps of a nominal trial that reaches the grasp pose; the approach before it is
# a kinematic sweep of collision queries, not steps.
STEPS_PER_TRIAL = sum(
    getattr(TrialParams(), f"{phase}_steps") for phase in ("close", "lift", "hold")
)


def bench_trials(n_objects: int = 3, max_trials: int = 200, seed: int = 0) -> dict[str, Any]:
    """Per-core speed of the contacts group and the nominal PyBullet trial on demo objects.

    Runs in this process on one core: prepares each object (cached), samples at the paper's
    density, times ``compute_contacts`` over all candidates and ``run_trials`` over up to
    ``max_trials`` force-closure grasps drawn with ``seed``.
    """
    params = JobParams.of(seed=seed)
    gripper = params.gripper
    rng = np.random.default_rng(seed)
    rows = []
    backend = None
    for entry in demo_corpus()[:n_objects]:
        times = StageTimes()
        found = object_metrics(entry, params, None, times, sandboxed=False)
        prepared, sampled, grasps = found.prepared, found.sampled, found.candidates
        backend = ray_backend(prepared.mesh)
        contact_seconds = times.stages["contacts"] + times.stages["centre"]
        closure = np.flatnonzero(found.store.aux["force_closure"] == 1)
        chosen = rng.choice(closure, size=min(max_trials, len(closure)), replace=False)
        world = world_for(gripper)
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        started = time.perf_counter()
        world.run_trials(grasps.centers[chosen], grasps.phis[chosen])
        trial_seconds = time.perf_counter() - started
        # The naive way: build the bodies again for every trial instead of restoring state.
        reloaded = chosen[: max(1, len(chosen) // 4)]
        started = time.perf_counter()
        for i in reloaded:
            world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
            world.run_trials(grasps.centers[i : i + 1], grasps.phis[i : i + 1])
        reload_seconds = time.perf_counter() - started
        # Naiver still: a fresh world (table, gripper, object) for every trial.
        started = time.perf_counter()
        for i in reloaded:
            fresh = PhysicsWorld(gripper)
            fresh.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
            fresh.run_trials(grasps.centers[i : i + 1], grasps.phis[i : i + 1])
            fresh.close()
        rebuild_seconds = time.perf_counter() - started
        # PyBullet's raw stepping rate with the same bodies, hand resting beside the object.
        world.load_object(prepared.collision_path, prepared.mass, prepared.body_pose)
        started = time.perf_counter()
        for _ in range(RAW_STEPS):
            world.p.stepSimulation(physicsClientId=world.client)
        raw_steps_per_s = RAW_STEPS / (time.perf_counter() - started)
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
                "trials_per_s_reloading_object": len(reloaded) / reload_seconds,
                "trials_per_s_rebuilding_world": len(reloaded) / rebuild_seconds,
                "raw_steps_per_s": raw_steps_per_s,
                "steps_per_trial": STEPS_PER_TRIAL,
            }
        )
    trial_rates = [r["trials_per_s"] for r in rows if r["trials_per_s"]]
    reload_ratio = [r["trials_per_s"] / r["trials_per_s_reloading_object"] for r in rows]
    rebuild_ratio = [r["trials_per_s"] / r["trials_per_s_rebuilding_world"] for r in rows]
    raw_share = [r["trials_per_s"] * STEPS_PER_TRIAL / r["raw_steps_per_s"] for r in rows]
    return {
        "benchmark": "trials",
        "machine": machine(),
        "ray_backend": backend,
        "objects": rows,
        "trials_per_s_per_core_median": float(np.median(trial_rates)) if trial_rates else None,
        "trials_per_s_per_core_range": [min(trial_rates), max(trial_rates)]
        if trial_rates
        else None,
        "restore_over_reload_object_median": float(np.median(reload_ratio)),
        "restore_over_rebuild_world_median": float(np.median(rebuild_ratio)),
        "trial_stepping_over_raw_stepping_median": float(np.median(raw_share)),
        "candidates_per_object_median": float(np.median([r["candidates"] for r in rows])),
        "contacts_candidates_per_s_median": float(
            np.median([r["contacts_candidates_per_s"] for r in rows])
        ),
    }
