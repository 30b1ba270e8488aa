"""One definition of a job's options, one evaluator registry, typed results: the house
rules of the job spec (``gmd.workers.job``) and of what is derived from it."""

import dataclasses
import inspect
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gmd.evaluator.model import Evaluator
from gmd.evaluator.provisional import ProvisionalRule
from gmd.evaluator.registry import (
    Decider,
    check_installable,
    evaluator_path,
    load_evaluator,
)
from gmd.schema.tables import OBJECTS_SCHEMA, ObjectRecord
from gmd.services.api.models import JobCreate
from gmd.services.cli import build_parser
from gmd.workers.job import JOB_DEFAULTS, JobSpec, is_local_option
from gmd.workers.params import JobParams
from gmd.workers.rendering import CameraParams
from gmd.workers.sampling import SamplingParams
from gmd.workers.trials import INVALID_REASONS, TrialCounts


def _subcommand(name: str):
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command")
    return commands.choices[name]


@pytest.mark.parametrize("command", ["run", "submit"])
def test_every_option_of_the_spec_is_an_option_of_the_command_with_its_default(command):
    actions = {a.dest: a for a in _subcommand(command)._actions}
    for name, info in JobSpec.model_fields.items():
        assert name in actions, name
        assert actions[name].default == info.default, name
        assert actions[name].help.startswith(info.description), name


def test_the_command_line_refuses_what_the_spec_refuses(capsys):
    from gmd.services.cli import main

    assert main(["run", "--demo", "--grid-step", "-1", "--out", "unused"]) == 2
    assert "grid_step: Input should be greater than 0" in capsys.readouterr().err
    assert main(["run", "--demo", "--exhaustive", "--metrics", "shape", "--out", "x"]) == 2
    assert "use one" in capsys.readouterr().err


def test_the_api_request_is_the_spec_without_its_local_options_and_with_a_corpus():
    fields = JobCreate.model_fields
    offered = {name for name in JobSpec.model_fields if not is_local_option(name)}
    assert set(fields) == offered | {"corpus"}
    assert {"exhaustive", "metrics"} <= set(JobSpec.model_fields) - offered
    for name in offered:
        assert fields[name].default == JobSpec.model_fields[name].default, name
        if name != "evaluator":  # narrowed to a name: a client never passes a path
            assert fields[name].metadata == JobSpec.model_fields[name].metadata, name
    schema = JobCreate.model_json_schema()
    assert schema["additionalProperties"] is False
    assert schema["properties"]["gripper"]["enum"] == ["default", "franka", "robotiq_2f85"]


def test_importing_the_spec_imports_no_pipeline():
    code = (
        "import sys, gmd.workers.job; "
        "print([m for m in ('gmd.workers.pipeline', 'gmd.workers.params', 'pybullet', "
        "'pyrender', 'trimesh', 'ray', 'sklearn') if m in sys.modules])"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_the_stage_parameters_follow_the_spec():
    params = JobParams.of(grid_step=0.02, angles=6, views=2, image_size=96, target_size=0.08)
    assert (params.sampling.grid_step, params.sampling.n_angles) == (0.02, 6)
    assert (params.camera.n_views, params.camera.width, params.camera.height) == (2, 96, 96)
    assert params.prepare.target_size == 0.08
    # A stage's other parameters are kept; the fields the spec sets follow the spec.
    shallow = JobParams.of(grid_step=0.02, sampling=SamplingParams(depth=0.02))
    assert (shallow.sampling.depth, shallow.sampling.grid_step) == (0.02, 0.02)
    changed = shallow.with_options(grid_step=0.03, gripper="franka")
    assert (changed.sampling.depth, changed.sampling.grid_step) == (0.02, 0.03)
    assert changed.gripper.name == "franka" and changed.gripper.max_opening == 0.08
    # A stage field set against the spec is refused, not silently overruled.
    with pytest.raises(ValueError, match="camera.n_views is the job option views"):
        JobParams(camera=CameraParams(n_views=3))
    with pytest.raises(ValueError, match="the gripper is the spec's option"):
        dataclasses.replace(JobParams(), gripper=changed.gripper)


def test_parameters_round_trip_and_read_the_layout_before_the_spec():
    params = JobParams.of(grid_step=0.02, angles=6, metrics="wrench", seed=3, limit=5)
    assert JobParams.from_dict(json.loads(json.dumps(params.to_dict()))) == params
    assert params.spec.groups == ("contacts", "wrench")
    legacy = params.to_dict()
    spec = legacy.pop("spec")
    for option in ("seed", "shard_size", "evaluator", "fill_in_budget"):
        legacy[option] = spec[option]
    legacy["groups"] = list(params.spec.groups)
    old = JobParams.from_dict(legacy)
    assert (old.spec.grid_step, old.spec.angles, old.spec.seed) == (0.02, 6, 3)
    assert old.spec.groups == params.spec.groups
    with pytest.raises(ValueError, match="invalid job parameters: spec.seed"):
        JobParams.from_dict({**params.to_dict(), "spec": {**spec, "seed": -1}})


def test_the_stage_defaults_are_the_specs():
    assert SamplingParams().grid_step == JOB_DEFAULTS.grid_step
    assert SamplingParams().n_angles == JOB_DEFAULTS.angles
    assert CameraParams().n_views == JOB_DEFAULTS.views
    assert CameraParams().width == CameraParams().height == JOB_DEFAULTS.image_size


def test_every_name_resolves_in_the_registry_to_a_decider_with_one_signature(tmp_path):
    default = load_evaluator("default")
    rule = load_evaluator("provisional", friction=0.5)
    assert isinstance(default, Evaluator) and isinstance(rule, ProvisionalRule)
    assert rule.friction == 0.5
    for decider in (default, rule):
        assert isinstance(decider, Decider)
    assert list(inspect.signature(ProvisionalRule.decide).parameters) == list(
        inspect.signature(Evaluator.decide).parameters
    )
    registry = tmp_path / "evaluators"
    assert evaluator_path("mine", registry) == registry / "mine"
    # Without a registry (a person's own run) a name is a directory; with one, never.
    assert evaluator_path("mine") == Path("mine")
    assert evaluator_path("../x", registry) == Path("../x")
    with pytest.raises(LookupError, match="no evaluator named 'mine'"):
        load_evaluator("mine", registry)
    for name in ("default", "with-scenes", "provisional", "../x", ""):
        with pytest.raises(ValueError, match="cannot name an evaluator"):
            check_installable(name)
    # The evaluator shipped beside the default, trained with the scenes' reference set too.
    with_scenes = load_evaluator("with-scenes", registry)
    assert isinstance(with_scenes, Evaluator)
    assert with_scenes.content_hash_ != default.content_hash_
    assert with_scenes.report_["rows"] > default.report_["rows"]


def test_an_object_record_is_a_row_of_the_objects_table():
    names = [f.name for f in dataclasses.fields(ObjectRecord)]
    assert names == OBJECTS_SCHEMA.names
    with pytest.raises(ValueError, match="status"):
        ObjectRecord("a", "a.obj", status="maybe")


def test_trial_counts_are_read_from_the_trials_invalid_codes():
    counts = TrialCounts()
    counts.add({"trial_invalid": np.array([0.0, 2.0, 0.0, 4.0, 2.0])})
    counts.add({"trial_invalid": np.array([1.0])})
    assert counts.trials == 6 and counts.n_invalid == 4
    assert counts.by_reason() == {
        INVALID_REASONS[0]: 1,
        INVALID_REASONS[1]: 2,
        INVALID_REASONS[3]: 1,
    }
