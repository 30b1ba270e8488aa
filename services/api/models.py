"""Every request, response and error model of the API, by domain.

Families follow the FastAPI template: ``XCreate`` is what a client sends, ``XPublic`` what it
gets back, ``XsPublic`` a list with its ``count``. ``Message`` is the body of every error.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, Field

from gmd.evaluator.decision import DEFAULT_FILL_IN_BUDGET
from gmd.schema.files import redact_paths
from gmd.services.store import FINISHED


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
EvaluatorName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")]


def public_corpus(corpus: str) -> str:
    """A job's corpus as readers see it: its name ("demo", "corpora/<id>"), never a path."""
    return Path(corpus).name if Path(corpus).is_absolute() else corpus


# -- jobs --------------------------------------------------------------------------------------


class JobCreate(BaseModel):
    corpus: PathText = Field(
        description="'demo', or a corpus directory under the server's data root"
    )
    limit: int | None = Field(default=None, ge=1, description="only the first N objects")
    grid_step: float = Field(default=0.005, gt=0, le=0.1, description="m between centres")
    angles: int = Field(default=20, ge=1, le=180)
    views: int = Field(default=5, ge=1, le=50)
    image_size: int = Field(default=600, ge=32, le=2048)
    shard_size: int = Field(default=4, ge=1, le=1000)
    gripper: PathText = "default"
    evaluator: EvaluatorName = Field(
        default="default",
        description="'default', 'provisional', or the name of an evaluator the operator "
        "registered (gmd evaluator install); never a path",
    )
    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    fill_in_budget: int = Field(
        default=DEFAULT_FILL_IN_BUDGET,
        ge=0,
        le=100_000,
        description="coarse positives per object labelled fully (spread over position and "
        "angle); the others are not kept; 0 for all",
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
