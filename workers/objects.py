"""One corpus object made ready for labelling: loaded and prepared, sampled, centred.

``prepare_entry`` is the one way to load and prepare a corpus entry, in a sandbox process
(the pipeline, the labelling pages: a stranger's file is parsed there) or in this process
(benchmarks and the grasp tester, on the project's own meshes). ``object_metrics`` goes on
to the candidates: sample, contacts, centre, and a metric store ready for any group.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gmd.workers.contacts import centre_on_contacts, compute_contacts
from gmd.workers.corpus import CorpusEntry
from gmd.workers.meshes import load_mesh
from gmd.workers.metric_context import ObjectContext
from gmd.workers.metrics import MetricStore
from gmd.workers.params import JobParams
from gmd.workers.preparation import PreparedObject, prepare_object
from gmd.workers.sampling import Candidates, sample_candidates
from gmd.workers.sandbox import SandboxLimits, run_sandboxed

# Re-exported: a job's seeded draws, defined with the scenes' (a light module).
from gmd.workers.scene_draws import object_rng  # noqa: F401
from gmd.workers.time_limits import StageTimes


@dataclass(frozen=True)
class PreparedEntry:
    """A corpus entry loaded and prepared: its mesh's content hash and the object."""

    content_hash: str
    prepared: PreparedObject


def load_and_prepare(path: str, params: JobParams, cache_dir: Path | None) -> PreparedEntry:
    """Load a corpus file and prepare its object (what the sandbox runs)."""
    loaded = load_mesh(path, params.limits)
    prepared = prepare_object(loaded, params.gripper, params.prepare, cache_dir)
    return PreparedEntry(loaded.content_hash, prepared)


def prepare_entry(
    entry: CorpusEntry, params: JobParams, cache_dir: Path | None, sandboxed: bool = True
) -> PreparedEntry:
    """Load and prepare ``entry`` as a job does (cached by content under ``cache_dir``).

    ``sandboxed`` parses and prepares in a child process with the job's time and memory
    limits (``params.limits``), for files from outside; ``False`` runs here.

    Raises
    ------
    MeshRejected
        when the mesh cannot be used, with the reason (or the sandbox's).
    """
    if not sandboxed:
        return load_and_prepare(entry.path, params, cache_dir)
    limits = SandboxLimits(params.limits.sandbox_seconds, params.limits.sandbox_memory_bytes)
    return run_sandboxed(
        load_and_prepare,
        entry.path,
        params,
        cache_dir,
        step="loading and preparing the mesh",
        limits=limits,
    )


@dataclass
class ObjectMetrics:
    """One prepared object's grasps and their metric store, before labelling.

    Attributes
    ----------
    sampled : Candidates, every sampled candidate
    candidates : Candidates, the distinct grasps after centring on their contacts
    sampled_id : (len(candidates),) int64, the sampled candidate each grasp came from
    store : MetricStore over ``candidates``, the contacts group computed
    """

    entry: PreparedEntry
    sampled: Candidates
    candidates: Candidates
    sampled_id: np.ndarray
    store: MetricStore

    @property
    def prepared(self) -> PreparedObject:
        return self.entry.prepared


def object_metrics(
    entry: CorpusEntry,
    params: JobParams,
    cache_dir: Path | None,
    times: StageTimes | None = None,
    sandboxed: bool = True,
) -> ObjectMetrics:
    """Load, prepare, sample, compute contacts and centre: a store ready for any metric.

    ``times`` (when given) gets each step's wall seconds.
    """
    times = times or StageTimes()
    with times.stage("prepare"):
        ready = prepare_entry(entry, params, cache_dir, sandboxed)
    return metrics_of(entry, ready, params, times)


def metrics_of(
    entry: CorpusEntry,
    ready: PreparedEntry,
    params: JobParams,
    times: StageTimes,
    neighbours: tuple[tuple[str, float, np.ndarray], ...] = (),
    obstacles=None,
) -> ObjectMetrics:
    """Sample, compute contacts and centre for an object already prepared: alone, or
    posed in a scene among ``neighbours`` and ``obstacles`` (``ObjectContext``)."""
    gripper, mesh = params.gripper, ready.prepared.mesh
    with times.stage("sample"):
        sampled = sample_candidates(mesh.bounds, gripper, params.sampling)
    with times.stage("contacts"):
        contacts = compute_contacts(mesh, sampled, gripper)
    with times.stage("centre"):
        candidates, contacts, sampled_id = centre_on_contacts(mesh, sampled, contacts, gripper)
    context = object_context(entry, params, ready.prepared, candidates, neighbours, obstacles)
    return ObjectMetrics(ready, sampled, candidates, sampled_id, MetricStore(context, contacts))


def object_context(
    entry: CorpusEntry,
    params: JobParams,
    prepared: PreparedObject,
    candidates: Candidates,
    neighbours: tuple[tuple[str, float, np.ndarray], ...] = (),
    obstacles=None,
) -> ObjectContext:
    """What the metric groups know of one prepared object and its grasps."""
    return ObjectContext(
        mesh=prepared.mesh,
        candidates=candidates,
        center_of_mass=prepared.com,
        mass=prepared.mass,
        collision_path=prepared.collision_path,
        body_pose=prepared.body_pose,
        gripper=params.gripper,
        metric_params=params.metric_params,
        trial_params=params.trial,
        seed=params.spec.seed,
        object_id=entry.object_id,
        neighbours=neighbours,
        obstacles=obstacles,
    )


def grasps_metrics(
    entry: CorpusEntry,
    params: JobParams,
    centers: np.ndarray,
    phis: np.ndarray,
    cache_dir: Path | None = None,
) -> MetricStore:
    """A metric store for given grasps of one object (prepared as a job would prepare it).

    Parameters
    ----------
    centers : (n, 3) float64, metres, in the prepared object's world frame
    phis : (n,) float64, radians
    """
    prepared = prepare_entry(entry, params, cache_dir).prepared
    grasps = Candidates(np.asarray(centers, np.float64), np.asarray(phis, np.float64))
    return MetricStore(object_context(entry, params, prepared, grasps))
