"""The job spec: every option a person sets for a job, with its default, limits and help.

``JobSpec`` is the only place a job's options are defined. The command line (``gmd run``,
``gmd submit`` and the benchmarks that take job options), the API's ``POST /v1/jobs`` body
and the dataset manifest's job record are derived from it, and ``gmd.workers.params``
resolves a spec into the parameters the pipeline's stages run with. Adding an option is
adding a field here. The module is light on purpose: importing it imports neither the
pipeline nor a native library, so the CLI and the API start at once.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from gmd.evaluator.decision import DEFAULT_EVALUATOR
from gmd.schema.metrics import resolve_groups
from gmd.workers.gripper import PRESETS

GripperName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
FillInName = Literal["even", "ranked"]
# gmd.evaluator.fine.OPERATING_POINTS, written here so that the spec imports no model.
OperatingPoint = Literal["votes", "precision", "training"]


def _no_nul(value: str) -> str:
    # A NUL cannot be part of a file name; refused here, it never reaches the file system.
    if "\x00" in value:
        raise ValueError("must not contain a NUL character")
    return value


# Objects a scene may hold: the instance masks count 254, and a shard's trials with every
# neighbour loaded grow with the square of the count.
MAX_SCENE_OBJECTS = 20

# An evaluator as a job names it: "default", "provisional", an installed name, or (only on a
# person's own machine) a directory; the API narrows it to names (``gmd.evaluator.registry``).
EvaluatorRef = Annotated[str, Field(min_length=1, max_length=4096), AfterValidator(_no_nul)]


class JobSpec(BaseModel):
    """A job's options, as a person sets them.

    Field descriptions are the help texts of the command line and the API; the limits are
    checked wherever a spec is made. ``local`` in a field's extra marks options the API does
    not offer (they cost hours an object and exist for analysis runs on one's own machine).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    limit: int | None = Field(
        default=None, ge=1, description="only the first N objects of the corpus"
    )
    shard_size: int = Field(
        default=4,
        ge=1,
        le=1000,
        description="objects per shard, at most: the job's last shards shrink to one object",
    )
    grid_step: float = Field(
        default=0.005, gt=0, le=0.1, description="metres between candidate centres"
    )
    angles: int = Field(default=20, ge=1, le=180, description="grasp angles in [-pi/2, pi/2)")
    views: int = Field(default=5, ge=1, le=50, description="depth images per object")
    image_size: int = Field(default=600, ge=32, le=2048, description="image side, pixels")
    target_size: float = Field(
        default=0.12,
        ge=0.0,
        le=1.0,
        description="metres, the longest side objects are scaled to; 0 keeps each mesh's "
        "own size (its units read as metres), shrunk only where it cannot fit the gripper",
    )
    gripper: GripperName = Field(default="default", description="gripper preset")
    seed: int = Field(
        default=0, ge=0, le=2**32 - 1, description="every random choice derives from it"
    )
    evaluator: EvaluatorRef = Field(
        default=DEFAULT_EVALUATOR,
        description="'default' (the shipped evaluator), 'with-scenes' (shipped, trained with "
        "the scenes' reference set too), 'provisional' (force closure and the nominal trial, "
        "no evaluator), or an installed evaluator's name; on one's own machine also an "
        "evaluator directory",
    )
    # At the paper's density about 24 fill-ins fit 10 CPU-seconds an object (`gmd bench
    # pipeline`, BENCHMARKS.md issue 19).
    fill_in_budget: int = Field(
        default=24,
        ge=0,
        le=100_000,
        description="coarse positives per object labelled fully, chosen by --fill-in; the "
        "others are not kept; 0 for all",
    )
    # Chosen by a rule fixed before the 100-object run of `gmd bench fill-in` (BENCHMARKS.md,
    # issue 31): the least CPU per judge-confirmed positive among the configurations whose
    # judged precision reaches 0.80. Only the even spread at `votes` did (0.96; ranked 0.79).
    fill_in: FillInName = Field(
        default="even",
        description="where the budget goes: 'ranked' (the likeliest coarse positives, then "
        "the neighbours of confirmed ones) or 'even' (spread over position and angle)",
    )
    fill_in_target: int = Field(
        default=0,
        ge=0,
        le=100_000,
        description="stop an object's ranked fill-in at this many positives; 0 spends the "
        "whole budget",
    )
    operating_point: OperatingPoint = Field(
        default="votes",
        description="the fine verdict: 'votes' (both models at their own precision "
        "thresholds), or a threshold on the calibrated quality: 'precision' (the target "
        "precision out of fold) or 'training' (as many positives as the judge finds)",
    )
    negatives_floor: int = Field(
        default=16,
        ge=0,
        le=100_000,
        description="negatives kept per object at least, where it has fewer positives (fine "
        "rejections first), so that an image without a positive still teaches",
    )
    scene_objects: str | None = Field(
        default=None,
        pattern=r"^[0-9]{1,2}:[0-9]{1,2}$",
        description="make cluttered scenes instead of single objects: MIN to MAX objects "
        "of the corpus each, drawn with the seed, dropped together onto the table and "
        "settled; every grasp is labelled among its neighbours",
        json_schema_extra={"metavar": "MIN:MAX"},
    )
    scenes: int | None = Field(
        default=None,
        ge=1,
        le=1_000_000,
        description="how many scenes a job with --scene-objects makes; by default as many "
        "as hold each object of the corpus once on average",
    )
    exhaustive: bool = Field(
        default=False,
        description="compute all 36 metrics for every candidate and keep every candidate",
        json_schema_extra={"local": True},
    )
    metrics: str | None = Field(
        default=None,
        max_length=1000,
        description="compute only these groups for every candidate and keep every "
        "candidate: 'priori', 'posteriori', 'all' or group names, comma-separated",
        json_schema_extra={"local": True, "metavar": "GROUPS"},
    )

    @model_validator(mode="after")
    def _a_graspable_size(self) -> JobSpec:
        if 0 < self.target_size <= 0.005:
            raise ValueError("target_size is 0 (each mesh's own size) or above 0.005 m")
        return self

    @model_validator(mode="after")
    def _one_group_choice(self) -> JobSpec:
        if self.exhaustive and self.metrics is not None:
            raise ValueError("exhaustive computes every group; metrics picks some: use one")
        if self.metrics is not None and not resolve_groups(self.metrics):
            raise ValueError("metrics names no group")
        return self

    @model_validator(mode="after")
    def _scenes_of_a_size(self) -> JobSpec:
        if self.scene_objects is not None:
            low, high = self.scene_range
            if not 1 <= low <= high <= MAX_SCENE_OBJECTS:
                raise ValueError(
                    f"scene_objects is MIN:MAX with 1 <= MIN <= MAX <= {MAX_SCENE_OBJECTS}"
                )
        elif self.scenes is not None:
            raise ValueError("scenes counts the scenes of a job with scene_objects")
        return self

    @property
    def scene_range(self) -> tuple[int, int] | None:
        """(MIN, MAX) objects a scene holds, or None for a job of single objects."""
        if self.scene_objects is None:
            return None
        low, high = self.scene_objects.split(":")
        return int(low), int(high)

    @property
    def groups(self) -> tuple[str, ...]:
        """Metric groups computed for every candidate, every candidate kept (exhaustive and
        analysis runs); empty for a labelling job, which computes only what labels need."""
        if self.exhaustive:
            return resolve_groups("all")
        return resolve_groups(self.metrics) if self.metrics is not None else ()

    @classmethod
    def parse(cls, values: dict[str, Any]) -> JobSpec:
        """A spec from plain values, validated.

        Raises
        ------
        ValueError
            naming each invalid option and why, in one line.
        """
        try:
            return cls.model_validate(values)
        except ValidationError as error:
            raise ValueError(f"invalid job options: {validation_problems(error)}") from None


def validation_problems(error: ValidationError) -> str:
    """A pydantic error as one line: ``field: why; field: why``."""
    return "; ".join(
        f"{'.'.join(map(str, e['loc'])) or 'options'}: {e['msg'].removeprefix('Value error, ')}"
        for e in error.errors()
    )


def is_local_option(name: str) -> bool:
    """Whether the option ``name`` is offered on one's own machine only (not by the API)."""
    extra = JobSpec.model_fields[name].json_schema_extra
    return isinstance(extra, dict) and bool(extra.get("local"))


# The spec's defaults, for the stage parameters whose fields the spec sets.
JOB_DEFAULTS = JobSpec()
