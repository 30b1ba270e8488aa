"""The quality experiment's corpora: generated kinds, random_urdfs slices, the named corpora
(demo, reference, household) and directories or manifests, joined by ``+``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from gmd.workers.corpus import (
    NAMED_CORPORA,
    CorpusEntry,
    discover_corpus,
    locate_corpus,
    open_corpus,
    random_objects,
)
from gmd.workers.generated import GeneratedSpec, generated_groups


def experiment_corpus(spec: str, corpora_dir: str | Path) -> dict[str, tuple[CorpusEntry, str]]:
    """The objects a corpus spec names, each with its group (the recipe of a generated
    object, else the corpus it came from).

    A spec is one or more parts joined by ``+``: a generated kind (``adversarial:COUNT:SEED``,
    written under ``corpora_dir`` unless already there), ``random_urdfs:FIRST:COUNT``, a
    named corpus (``demo``, ``reference``, ``household``), or a directory or manifest.
    Objects of generated corpora and directories are named ``<corpus>/<file>``, so two
    corpora of the same kind cannot give two objects one name.

    Returns
    -------
    objects : object_id to (entry, group), in the spec's order

    Raises
    ------
    ValueError
        for a malformed part or an object named twice; CorpusError for a missing path.
    """
    objects: dict[str, tuple[CorpusEntry, str]] = {}

    def add(entry: CorpusEntry, group: str) -> None:
        if entry.object_id in objects:
            raise ValueError(f"{spec!r} names object {entry.object_id} twice")
        objects[entry.object_id] = (entry, group)

    for part in spec.split("+"):
        generated = GeneratedSpec.parse(part)
        if generated is not None:
            directory = generated.write(corpora_dir)
            groups = generated_groups(directory)
            for entry in discover_corpus(directory):
                add(
                    dataclasses.replace(entry, object_id=f"{generated.name}/{entry.object_id}"),
                    groups.get(entry.object_id, generated.kind),
                )
        elif part.startswith("random_urdfs:"):
            try:
                first, count = (int(n) for n in part.split(":")[1:])
            except ValueError:
                raise ValueError(
                    f"random_urdfs takes random_urdfs:FIRST:COUNT, not {part!r}"
                ) from None
            for entry in random_objects(first, count):
                add(entry, "random_urdfs")
        elif part in NAMED_CORPORA:
            for entry in open_corpus(part):
                add(entry, part)
        else:
            located = Path(locate_corpus(part))
            name = located.name if located.is_dir() else located.stem
            groups = generated_groups(located) if located.is_dir() else {}
            for entry in open_corpus(part):
                add(
                    dataclasses.replace(entry, object_id=f"{name}/{entry.object_id}"),
                    groups.get(entry.object_id, name),
                )
    return objects
