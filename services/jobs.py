"""Jobs as the job store keeps them: queueing one, its corpus, its parameters, its evaluator.

What the API and ``gmd submit`` need to queue a job and what a coordinator needs to run a
stored one, without Ray: the API process never imports it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gmd.evaluator.registry import Decider, evaluator_record, load_evaluator
from gmd.services.store import JobStore
from gmd.workers.corpus import CorpusEntry, open_corpus
from gmd.workers.params import JobParams
from gmd.workers.scene_draws import annotations, job_items


def job_evaluator(params: JobParams, registry: Path | None = None) -> tuple[dict, Decider]:
    """The evaluator a job labels with, loaded afresh and verified, and what the dataset
    records of it (``gmd.evaluator.registry``).

    Raises
    ------
    ValueError
        when it cannot label at the job's operating point (an evaluator trained before the
        calibrated quality): the job fails before its first object, not object by object.
    """
    name = params.spec.evaluator
    decider = load_evaluator(name, registry, params.gripper.friction)
    decider.check_operating_point(params.spec.operating_point)
    return evaluator_record(name, decider, registry), decider


def submit_job(
    store: JobStore,
    corpus: str,
    dataset: str,
    params: JobParams,
    data_root: Path | None = None,
    submitter: str | None = None,
    max_active: int | None = None,
) -> str:
    """Queue a job for a coordinator; returns its id.

    ``corpus`` is ``"demo"``, a path relative to ``data_root`` (what the API stores), or an
    absolute path (an operator's ``gmd submit``); see ``job_corpus``. The job's objects are
    the first ``params.spec.limit`` of it. With ``max_active``, ``QueueFull`` where the
    submitter has that many queued and running jobs already (``JobStore.create_job``).
    """
    entries = job_corpus(corpus, data_root, params.spec.limit)
    payload = {"job": params.to_dict()}
    dataset = str(Path(dataset).resolve())
    objects = annotations(job_items(entries, params.spec))  # a scene job: its scenes' objects
    return store.create_job(corpus, dataset, payload, objects, submitter, max_active).id


def job_corpus(corpus: str, data_root: Path | None, limit: int | None) -> list[CorpusEntry]:
    """The objects of a stored job's corpus: a relative name is looked up under the data
    root (and may not leave it); an absolute path, which only an operator's own command
    stores, is taken as it is."""
    root = None if data_root is None or Path(corpus).is_absolute() else data_root
    return open_corpus(corpus, root, limit)


def stored_params(payload: dict[str, Any]) -> JobParams:
    """A stored job's parameters; a job queued before the spec kept its limit beside them."""
    params = JobParams.from_dict(payload["job"])
    if payload.get("limit") is not None and params.spec.limit is None:
        params = params.with_options(limit=payload["limit"])
    return params
