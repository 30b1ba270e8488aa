"""The evaluators a job may name, resolved in one place.

``default`` is the shipped evaluator, ``with-scenes`` the one shipped beside it (trained on
the reference set of single objects and the one of scenes), and ``provisional`` the rule
used without one (force closure and the nominal trial). Any other name is an evaluator an
operator installed into a registry folder (``<data root>/evaluators``, ``gmd evaluator
install``); without a registry (a person's own ``gmd run``) it may also be an evaluator
directory. Whatever a name resolves to decides with the same ``decide``, so no caller asks
which it has.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from gmd.evaluator.decision import DEFAULT_EVALUATOR, PROVISIONAL, Decision, FillIn, MetricSource
from gmd.evaluator.directory import EvaluatorError, default_evaluator_path
from gmd.evaluator.model import Evaluator
from gmd.evaluator.provisional import ProvisionalRule

# What an installed evaluator may be called: a name, never a path.
EVALUATOR_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
# The evaluators shipped in this package, by name: their folders beside this module.
SHIPPED_EVALUATORS = {DEFAULT_EVALUATOR: "default", "with-scenes": "with-scenes"}
RESERVED_NAMES = (*SHIPPED_EVALUATORS, PROVISIONAL)


@runtime_checkable
class Decider(Protocol):
    """What labels a job's grasps: an ``Evaluator`` or the ``ProvisionalRule``."""

    evaluator_id_: str
    content_hash_: str

    def check_operating_point(self, operating_point: str) -> None: ...

    def decide(
        self,
        metrics: MetricSource | np.ndarray,
        fill_in: FillIn | None = None,
        sequential: bool = True,
        operating_point: str = "votes",
    ) -> Decision: ...


def evaluator_path(name: str, registry: Path | None = None) -> Path:
    """The directory of the evaluator ``name`` (not for ``provisional``, which has none).

    With a ``registry`` a plain name is an installed evaluator there; anything else is a
    directory, which only a person's own command passes (the API takes names only).
    """
    if name == DEFAULT_EVALUATOR:
        return default_evaluator_path()
    if name in SHIPPED_EVALUATORS:
        return default_evaluator_path().with_name(SHIPPED_EVALUATORS[name])
    if registry is not None and EVALUATOR_NAME.fullmatch(name):
        return Path(registry) / name
    return Path(name)


def load_evaluator(name: str, registry: Path | None = None, friction: float = 0.8) -> Decider:
    """The evaluator ``name`` names, loaded afresh and verified (the files may have changed
    since this process last read them).

    Parameters
    ----------
    friction : float, the job's gripper friction, which the provisional rule's force
        closure uses (a trained evaluator learnt it with its metrics)

    Raises
    ------
    LookupError
        for a name that is neither built in nor installed in ``registry``.
    EvaluatorError
        for an evaluator directory that cannot be trusted or read.
    """
    if name == PROVISIONAL:
        return ProvisionalRule(friction)
    path = evaluator_path(name, registry)
    if registry is not None and name not in SHIPPED_EVALUATORS and not path.is_dir():
        shipped = ", ".join(repr(n) for n in SHIPPED_EVALUATORS)
        raise LookupError(
            f"no evaluator named {name!r}: jobs name {shipped}, 'provisional' or one the "
            "operator installed (gmd evaluator install)"
        )
    return Evaluator.load(path)


@cache
def cached_evaluator(name: str, registry: Path | None = None, friction: float = 0.8) -> Decider:
    """This process's copy of ``load_evaluator(name, registry, friction)``, loaded once."""
    return load_evaluator(name, registry, friction)


def evaluator_record(name: str, decider: Decider, registry: Path | None = None) -> dict:
    """What a dataset records of the evaluator that labelled it: its name, id and content
    hash (no path: the record goes into datasets that others read)."""
    if isinstance(decider, ProvisionalRule):
        return {"id": PROVISIONAL}
    return {
        "name": name if registry is not None else Path(name).name,
        "id": decider.evaluator_id_,
        "content_hash": decider.content_hash_,
    }


def check_installable(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` may name an installed evaluator."""
    if not EVALUATOR_NAME.fullmatch(name) or name in RESERVED_NAMES:
        raise ValueError(
            f"{name!r} cannot name an evaluator: use letters, digits, '.', '_' and '-' "
            f"(up to 64), and none of {', '.join(repr(n) for n in RESERVED_NAMES)}"
        )


def installed_evaluators(registry: Path) -> list[dict]:
    """Every evaluator installed in ``registry``: its name and content hash, or why it
    cannot be used."""
    found = []
    for path in sorted(registry.iterdir()) if registry.is_dir() else []:
        if path.name.startswith(".") or not path.is_dir():
            continue
        try:
            evaluator = Evaluator.load(path)
            found.append({"name": path.name, "content_hash": evaluator.content_hash_})
        except EvaluatorError as error:
            found.append({"name": path.name, "error": str(error)})
    return found
