"""A bad mesh fails alone: a hostile corpus runs to the end, every good object is annotated,
every bad one has its own reason, nothing outside the corpus is read, and the sandbox
survives crashes, loops and memory bombs."""

import ctypes
import os
import sys
import time

import pytest

from gmd.schema import open_dataset
from gmd.services.coordinator import run_job
from gmd.workers.corpus import discover_corpus
from gmd.workers.meshes import LoadLimits, MeshRejected, load_mesh
from gmd.workers.params import JobParams
from gmd.workers.sandbox import SandboxFailure, SandboxLimits, run_sandboxed

from .hostile_corpus import make_hostile_corpus

GOOD = {"good-a.stl", "nested/good-b.obj", "parts/part.obj"}


def _segfault():
    """Read address 0 in native code: a real SIGSEGV, as a crashing loader would cause."""
    return ctypes.string_at(0)


def _spin():
    while True:
        pass


def _allocate():
    return bytearray(8 * 1024**3)


def _reject():
    raise MeshRejected("not a mesh I like")


def _fail():
    raise KeyError("deep inside")


def test_the_sandbox_turns_crashes_loops_and_bombs_into_reasons():
    assert run_sandboxed(sum, [1, 2, 3]) == 6
    assert run_sandboxed(dict, a=1) == {"a": 1}
    cases = [
        (_segfault, SandboxLimits(), "crashed (SIGSEGV)"),
        (_spin, SandboxLimits(seconds=1), "took longer than 1 s"),
        (_allocate, SandboxLimits(memory_bytes=256 * 1024**2), "more than 256 MiB of memory"),
        (_fail, SandboxLimits(), "failed: KeyError: 'deep inside'"),
    ]
    for function, limits, reason in cases:
        started = time.monotonic()
        with pytest.raises(SandboxFailure, match=reason.replace("(", r"\(").replace(")", r"\)")):
            run_sandboxed(function, step="the test step", limits=limits)
        assert time.monotonic() - started < 20
    with pytest.raises(MeshRejected, match="not a mesh I like") as raised:
        run_sandboxed(_reject)
    assert type(raised.value) is MeshRejected  # a rejection passes through as itself
    assert os.getpid() and sys.modules  # and this process is still here to say so


def test_no_input_reads_a_file_outside_the_corpus(tmp_path):
    corpus, expected = make_hostile_corpus(tmp_path)
    outside = (tmp_path / "outside").resolve()
    opened = []

    def audit(event, args):
        if event == "open" and isinstance(args[0], str | bytes | os.PathLike):
            opened.append(os.path.realpath(os.fsdecode(args[0])))

    sys.addaudithook(audit)  # hooks cannot be removed; this one only appends paths
    recording = len(opened)
    for entry in discover_corpus(corpus):
        if entry.object_id == "bomb.ply":
            continue  # it is for the sandbox's memory limit, not for this process
        try:
            load_mesh(entry.path)
        except MeshRejected:
            pass
    seen = opened[recording:]
    assert str((corpus / "good-a.stl").resolve()) in seen  # the hook does see reads
    leaked = [path for path in seen if path.startswith(str(outside))]
    assert not leaked, f"read outside the corpus: {leaked}"


def test_a_hostile_corpus_finishes_with_every_good_object_annotated(ray_session, tmp_path):
    corpus, expected = make_hostile_corpus(tmp_path)
    entries = discover_corpus(corpus)
    assert {e.object_id for e in entries} == GOOD | set(expected)
    params = JobParams.of(
        grid_step=0.02,
        angles=4,
        views=1,
        image_size=64,
        shard_size=4,
        evaluator="provisional",
        limits=LoadLimits(sandbox_seconds=120, sandbox_memory_bytes=512 * 1024**2),
    )
    progress = run_job(entries, tmp_path / "out", params)
    assert progress.failed == len(expected) and not progress.shards_failed
    objects = open_dataset(str(tmp_path / "out")).objects().to_pylist()
    by_id = {row["object_id"]: row for row in objects}
    assert set(by_id) == GOOD | set(expected)
    for object_id in GOOD:
        assert by_id[object_id]["status"] == "ok" and by_id[object_id]["n_positive"] > 0
    for object_id, reason in expected.items():
        row = by_id[object_id]
        assert row["status"] == "failed" and reason in row["error"], (object_id, row["error"])
