"""A job's command-line options, derived from the job spec (``gmd.workers.job.JobSpec``).

Each field of the spec becomes an option (``grid_step`` is ``--grid-step``) with the field's
type, default, choices and description; the values come back as a validated ``JobSpec``.
``gmd run`` and ``gmd submit`` take every option; the benchmarks and the reference-set
builder take the ones they vary, with defaults of their own where they differ.
``corpus_spec`` reads the corpus those commands name.
"""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic.fields import FieldInfo

from gmd.workers.job import JobSpec

# The attribute of parsed arguments that lists the spec options a parser added.
_ADDED = "_job_options"


def add_job_options(
    parser: argparse.ArgumentParser,
    only: Iterable[str] | None = None,
    defaults: Mapping[str, Any] | None = None,
) -> None:
    """Add the spec's options to ``parser``: all of them, or those named in ``only``;
    ``defaults`` replaces some defaults (a benchmark's own)."""
    names = list(JobSpec.model_fields if only is None else only)
    defaults = dict(defaults or {})
    for name in names:
        _add_option(parser, name, JobSpec.model_fields[name], defaults.get(name))
    parser.set_defaults(**{_ADDED: names})


def _add_option(parser, name: str, info: FieldInfo, default: Any) -> None:
    default = info.default if default is None else default
    flag = "--" + name.replace("_", "-")
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    kind = _plain_type(info.annotation)
    if kind is bool:
        parser.add_argument(flag, action="store_true", help=info.description)
        return
    options: dict[str, Any] = {"default": default, "metavar": extra.get("metavar")}
    if typing.get_origin(kind) is typing.Literal:
        options["choices"] = typing.get_args(kind)
        options.pop("metavar")
    else:
        options["type"] = kind
    shown = "none" if default is None else default
    parser.add_argument(flag, help=f"{info.description} ({shown})", **options)


def _plain_type(annotation: Any) -> Any:
    """The type an option parses: ``int | None`` is ``int``, ``Annotated[str, ...]`` ``str``."""
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    return annotation


def spec_from_args(args: argparse.Namespace, **overrides: Any) -> JobSpec:
    """The job spec of parsed arguments (the options ``add_job_options`` added), validated;
    ``overrides`` set options the command fixes itself.

    Raises
    ------
    ValueError
        naming each invalid option and why.
    """
    values = {name: getattr(args, name) for name in getattr(args, _ADDED)}
    return JobSpec.parse({**values, **overrides})


def corpus_spec(args) -> str:
    """The corpus a command names: ``"demo"`` for ``--demo``, else its CORPUS argument."""
    if args.demo == bool(args.corpus):
        raise ValueError("give a CORPUS path or --demo (one of them)")
    return "demo" if args.demo else args.corpus
