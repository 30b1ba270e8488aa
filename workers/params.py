"""A job's parameters as the pipeline's stages run with them: its spec, resolved.

``JobParams`` holds the job's spec (``gmd.workers.job.JobSpec``, what a person set) and
the stages' own parameters: the gripper of the spec's preset; the sampling, preparation and
camera parameters, into which the spec's options are set; and the trial, metric and load
parameters, which no job option sets (benchmarks and tests vary them). It is what the
dataset manifest records and what a worker receives.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from pydantic import TypeAdapter, ValidationError

from gmd.workers.gripper import PRESETS, GripperSpec
from gmd.workers.job import JOB_DEFAULTS, JobSpec, validation_problems
from gmd.workers.meshes import LoadLimits
from gmd.workers.metric_context import MetricParams
from gmd.workers.preparation import PrepareParams
from gmd.workers.rendering import CameraParams
from gmd.workers.sampling import SamplingParams
from gmd.workers.trials import TrialParams

# The stage parameter fields each of the spec's options sets: (stage, field name). The one
# table that joins the spec to the stages, read both ways (resolving and checking).
SET_BY_SPEC: dict[str, tuple[tuple[str, str], ...]] = {
    "grid_step": (("sampling", "grid_step"),),
    "angles": (("sampling", "n_angles"),),
    "views": (("camera", "n_views"),),
    "image_size": (("camera", "width"), ("camera", "height")),
    "target_size": (("prepare", "target_size"),),
}
# Options added since jobs were first stored, at the value that gives the behaviour before
# them (issue 31: the even fill-in, no floor of negatives).
BEFORE_OPTION: dict[str, Any] = {"fill_in": "even", "negatives_floor": 0}
_STAGE_TYPES = {"sampling": SamplingParams, "camera": CameraParams, "prepare": PrepareParams}


@dataclass(frozen=True)
class JobParams:
    """Everything that determines a job's output; recorded in the dataset manifest.

    ``gripper``, ``sampling``, ``camera`` and ``prepare`` follow the spec: left out they are
    made from it; given, a field the spec sets must be left at its default (it is then set
    from the spec) or agree with the spec, so a stage never runs with another value than
    the one recorded as the job's option. ``JobParams.of(grid_step=0.02, ...)`` makes one
    from options; ``with_options`` changes some.
    """

    spec: JobSpec = JOB_DEFAULTS
    gripper: GripperSpec | None = None
    sampling: SamplingParams | None = None
    camera: CameraParams | None = None
    prepare: PrepareParams | None = None
    trial: TrialParams = field(default_factory=TrialParams)
    limits: LoadLimits = field(default_factory=LoadLimits)
    metric_params: MetricParams = field(default_factory=MetricParams)
    # Noisy trials one draw at a time, stopped once they cannot change a grasp's label.
    sequential_trials: bool = True

    def __post_init__(self) -> None:
        preset = PRESETS[self.spec.gripper]
        if self.gripper is None:
            object.__setattr__(self, "gripper", preset)
        elif self.gripper.name != preset.name:
            raise ValueError(
                f"the gripper is the spec's option: {self.gripper.name!r} given, the spec "
                f"names {preset.name!r}"
            )
        for stage, kind in _STAGE_TYPES.items():
            given = getattr(self, stage)
            object.__setattr__(self, stage, _follow_spec(self.spec, stage, given or kind()))

    @classmethod
    def of(cls, **values: Any) -> JobParams:
        """Parameters from job options (``JobSpec`` fields) and stage parameters (this
        class's fields), e.g. ``JobParams.of(grid_step=0.02, limits=LoadLimits(...))``."""
        options = {k: v for k, v in values.items() if k in JobSpec.model_fields}
        stages = {k: v for k, v in values.items() if k not in options}
        return cls(JobSpec.parse(options), **stages)

    def with_options(self, **options: Any) -> JobParams:
        """These parameters with some job options changed (stage parameters kept, the
        fields the spec sets following the new spec)."""
        spec = JobSpec.parse({**self.spec.model_dump(), **options})
        stages = {stage: _spec_fields_reset(getattr(self, stage)) for stage in _STAGE_TYPES}
        gripper = None if "gripper" in options else self.gripper
        return dataclasses.replace(self, spec=spec, gripper=gripper, **stages)

    def to_dict(self) -> dict[str, Any]:
        """The parameters as JSON values (tuples become lists), for manifests and tasks."""
        return _JOB_PARAMS.dump_python(self, mode="json")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> JobParams:
        """Parameters from ``to_dict``'s output (or a manifest's from before the spec,
        whose options were fields of their stages), validated.

        Raises
        ------
        ValueError
            naming each invalid parameter and why, in one line.
        """
        if "spec" not in values:
            values = _with_spec(values)
        if isinstance(values.get("spec"), dict):
            # A job stored before an option existed keeps the behaviour it was queued with,
            # so that resuming it labels and keeps the same grasps.
            values = {**values, "spec": {**BEFORE_OPTION, **values["spec"]}}
        try:
            return _JOB_PARAMS.validate_python(values)
        except ValidationError as error:
            raise ValueError(f"invalid job parameters: {validation_problems(error)}") from None


_JOB_PARAMS = TypeAdapter(JobParams)


def _follow_spec(spec: JobSpec, stage: str, given):
    """``given`` (a stage's parameters) with the spec's options set into it."""
    defaults = _STAGE_TYPES[stage]()
    changes = {}
    for option, targets in SET_BY_SPEC.items():
        wanted = getattr(spec, option)
        for target_stage, name in targets:
            if target_stage != stage:
                continue
            value = getattr(given, name)
            if value != getattr(defaults, name) and value != wanted:
                raise ValueError(
                    f"{stage}.{name} is the job option {option}: set it in the spec "
                    f"({option}={value!r}), not in the stage parameters"
                )
            changes[name] = wanted
    return dataclasses.replace(given, **changes)


def _spec_fields_reset(stage_params):
    """A stage's parameters with the fields the spec sets back at their defaults."""
    defaults = type(stage_params)()
    names = {name for targets in SET_BY_SPEC.values() for _, name in targets}
    present = {f.name for f in dataclasses.fields(stage_params)} & names
    return dataclasses.replace(stage_params, **{n: getattr(defaults, n) for n in present})


def _with_spec(values: dict[str, Any]) -> dict[str, Any]:
    """A parameter dict of the layout before the spec (schema 2.1 manifests, the shipped
    reference set), with its options gathered into a spec."""
    values = dict(values)
    options: dict[str, Any] = {}
    for option, targets in SET_BY_SPEC.items():
        stage, name = targets[0]
        if name in values.get(stage, {}):
            options[option] = values[stage][name]
    for option in ("seed", "shard_size", "evaluator", "fill_in_budget"):
        if option in values:
            options[option] = values.pop(option)
    groups = values.pop("groups", ())
    if groups:
        options["metrics"] = ",".join(groups)
    gripper = values.get("gripper", {}).get("name")
    if gripper in PRESETS:
        options["gripper"] = gripper
    values["spec"] = options
    return values
