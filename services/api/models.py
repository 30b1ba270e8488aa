"""Every request, response and error model of the API, by domain.

Families follow the FastAPI template: ``XCreate`` is what a client sends, ``XPublic`` what it
gets back, ``XsPublic`` a list with its ``count``. ``Message`` is the body of every error.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model

from gmd.evaluator.registry import EVALUATOR_NAME
from gmd.schema.files import redact_paths
from gmd.services.store import FINISHED
from gmd.workers.job import JobSpec, is_local_option


class Message(BaseModel):
    """An error: what went wrong, for a person to read."""

    detail: str


def _no_nul(value: str) -> str:
    # A NUL cannot be part of a file name; refused here, it never reaches the file system.
    if "\x00" in value:
        raise ValueError("must not contain a NUL character")
    return value


# Text that may become part of a path: corpus names, object ids.
PathText = Annotated[str, AfterValidator(_no_nul)]

# An evaluator a job may name: "default", "provisional" or one the operator registered.
EvaluatorName = Annotated[str, Field(pattern=f"^{EVALUATOR_NAME.pattern}$")]


def public_corpus(corpus: str) -> str:
    """A job's corpus as readers see it: its name ("demo", "corpora/<id>"), never a path."""
    return Path(corpus).name if Path(corpus).is_absolute() else corpus


# -- jobs --------------------------------------------------------------------------------------


def _job_create_fields() -> dict[str, Any]:
    """The request's fields: the corpus, and every option of the job spec the API offers
    (``gmd.workers.job``; the local-only analysis options are left out), the evaluator
    narrowed to a name."""
    fields: dict[str, Any] = {
        "corpus": (
            PathText,
            Field(description="'demo', or a corpus directory under the server's data root"),
        )
    }
    for name, info in JobSpec.model_fields.items():
        if not is_local_option(name):
            fields[name] = (info.annotation, info)
    spec_evaluator = JobSpec.model_fields["evaluator"]
    fields["evaluator"] = (
        EvaluatorName,
        Field(
            default=spec_evaluator.default,
            description="'default', 'provisional', or the name of an evaluator the operator "
            "installed (gmd evaluator install); never a path",
        ),
    )
    return fields


JobCreate = create_model(
    "JobCreate",
    __config__=ConfigDict(extra="forbid"),
    __doc__="A corpus job to queue: the corpus and the job's options (the job spec's).",
    **_job_create_fields(),
)


class JobError(BaseModel):
    object_id: str
    error: str | None


class JobPublic(BaseModel):
    id: str
    state: str
    corpus: str
    objects_total: int
    objects_done: int
    objects_failed: int
    grasps: int
    positives: int
    objects_per_minute: float | None
    eta_seconds: float | None
    cancel_requested: bool
    error: str | None
    errors: list[JobError] = []
    created: str
    started: str | None
    finished: str | None

    @classmethod
    def of(cls, job, failed_objects) -> JobPublic:
        """A stored job with its failed objects, as clients see it (rate and ETA included)."""
        rate = eta = None
        if job.started is not None and job.objects_done:
            end = job.finished or _now_like(job.started)
            minutes = max((end - job.started).total_seconds() / 60, 1e-9)
            rate = job.objects_done / minutes
            eta = max(job.objects_total - job.objects_done, 0) / rate * 60
        return cls(
            id=job.id,
            state=job.state,
            corpus=public_corpus(job.corpus),
            objects_total=job.objects_total,
            objects_done=job.objects_done,
            objects_failed=job.objects_failed,
            grasps=job.grasps,
            positives=job.positives,
            objects_per_minute=rate,
            eta_seconds=eta if job.state not in FINISHED else 0.0 if rate else None,
            cancel_requested=job.cancel_requested,
            error=redact_paths(job.error),
            errors=[
                JobError(object_id=o.object_id, error=redact_paths(o.error)) for o in failed_objects
            ],
            created=_iso(job.created),
            started=_iso(job.started),
            finished=_iso(job.finished),
        )


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


def _iso(value: datetime.datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def _now_like(reference: datetime.datetime) -> datetime.datetime:
    """Now, naive or aware as ``reference`` is (SQLite hands back naive times)."""
    now = datetime.datetime.now(datetime.UTC)
    return now if reference.tzinfo is not None else now.replace(tzinfo=None)


# -- corpora -----------------------------------------------------------------------------------


class CorpusPublic(BaseModel):
    corpus_id: str
    corpus: str = Field(description="the value to pass as a job's corpus")
    files: int
    bytes: int


# -- shards and previews -----------------------------------------------------------------------


class PreviewPublic(BaseModel):
    shard_id: str
    image_id: int
    object_id: str
    url: str


class PreviewsPublic(BaseModel):
    data: list[PreviewPublic]
    count: int


# -- the evaluator -----------------------------------------------------------------------------


class EvaluateRequest(BaseModel):
    metrics: list[list[float | None]] = Field(
        description="one row of the 36 metrics per grasp, in registry order; null = unknown"
    )


class EvaluatePublic(BaseModel):
    label: list[int]
    stage: list[str]
    p_xgb: list[float | None]
    p_svm: list[float | None]


class Grasp(BaseModel):
    x: float
    y: float
    z: float
    phi: float


class GraspsEvaluate(BaseModel):
    corpus: PathText = Field(description="'demo', or a corpus under the data root (e.g. an upload)")
    object_id: PathText = Field(description="the object within the corpus, as in objects.parquet")
    grasps: list[Grasp] = Field(description="grasps in the prepared object's world frame")


class GraspsEvaluatePublic(EvaluatePublic):
    metrics: dict[str, list[float | None]]
    computed: dict[str, int] = Field(description="candidates each metric group was computed for")


class EvaluatorPublic(BaseModel):
    evaluator_id: str
    content_hash: str
    metric_names: list[str]
    thresholds: dict[str, float]
    report: dict[str, Any]


# -- labelling ---------------------------------------------------------------------------------


class PoolPublic(BaseModel):
    name: str
    candidates: int
    labelled: int
    order: str = Field(description="'uncertainty' (evaluator least sure first) or 'stratified'")


class PoolsPublic(BaseModel):
    data: list[PoolPublic]
    count: int


class ProgressPublic(BaseModel):
    labelled: int = Field(description="candidates accepted or rejected by anyone")
    total: int
    mine: int = Field(description="labels this annotator gave, skips included")


class CandidatePublic(BaseModel):
    pool: str
    candidate: int
    object_id: str
    x: float
    y: float
    z: float
    phi: float
    grasp_width: float | None
    margin: float | None = Field(description="evaluator's distance to its decision, if any")
    views: dict[str, str]


class NextPublic(BaseModel):
    candidate: CandidatePublic | None = Field(description="null when the pool is done")
    progress: ProgressPublic
    order: str


# A name shown on the page and stored with each label: letters, digits and . @ + - space.
AnnotatorName = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[\w.@+\- ]+$")]


class LabelCreate(BaseModel):
    candidate: int = Field(ge=0)
    decision: Literal["accept", "reject", "skip"]
    annotator: AnnotatorName


class Annotator(BaseModel):
    annotator: AnnotatorName


class LabelPublic(BaseModel):
    id: int
    pool: str
    candidate: int
    object_id: str
    decision: str
    annotator: str
    created: str

    @classmethod
    def of(cls, label) -> LabelPublic:
        return cls(
            id=label.id,
            pool=label.pool,
            candidate=label.candidate,
            object_id=label.object_id,
            decision=label.decision,
            annotator=label.annotator,
            created=label.created.isoformat(),
        )


class LabelsPublic(BaseModel):
    data: list[LabelPublic]
    count: int
