"""Shared fixtures: one local Ray for the session, a private preparation cache, test meshes.

Helpers that test files import (meshes, service settings, a quick job) are in ``helpers``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from .helpers import box_on_table

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")

# The long families (pyproject.toml's markers); each of their tests is `slow` too, so that
# `make test-fast` (-m "not slow") leaves them out and `make test` runs them.
SLOW_FAMILIES = ("chaos", "soak", "browser", "fuzz", "bench", "cluster", "physics", "deploy")


def pytest_collection_modifyitems(items):
    for item in items:
        if any(item.get_closest_marker(family) for family in SLOW_FAMILIES):
            item.add_marker(pytest.mark.slow)
        # Under pytest-xdist (`--dist loadgroup`) the tests that read the shared dataset run
        # in one worker, so it is built once rather than once per worker.
        if "small_dataset" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("small_dataset"))


@pytest.fixture(scope="session")
def ray_session():
    import ray

    ray.init(
        # A new local instance, never a cluster another test (or process) left running.
        address="local",
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=200 * 1024 * 1024,
    )
    yield ray
    ray.shutdown()


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory, monkeypatch):
    # One cache per test session: tests must not read a developer's ~/.cache.
    cache = tmp_path_factory.getbasetemp() / "gmd-cache"
    monkeypatch.setenv("GMD_CACHE_DIR", str(cache))
    return cache


@pytest.fixture
def write_box(tmp_path):
    """Write a box mesh file and return its path."""

    def write(name="box.stl", extents=(0.04, 0.06, 0.05)):
        path = tmp_path / name
        box_on_table(extents).export(path)
        return path

    return write


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def small_dataset(ray_session, tmp_path_factory):
    """A real dataset made by ``gmd run``: demo objects 000 and 009 on a 2 cm grid, one shard
    each, two views of 160 px, labelled by the shipped evaluator. Shared read-only by the
    consumer tests. (Not 000 and 001: the evaluator trained on the judge's labels finds no
    good grasp of 001 at this grid, and the consumer tests want grasps in every image.)"""
    import contextlib
    import io
    import shutil
    from pathlib import Path

    import pybullet_data

    from gmd.services.cli import main

    base = tmp_path_factory.mktemp("small")
    for name in ("000", "009"):
        shutil.copytree(
            Path(pybullet_data.getDataPath()) / "random_urdfs" / name,
            base / "corpus" / "random_urdfs" / name,
        )
    out = base / "dataset"
    args = ["run", str(base / "corpus"), "--shard-size", "1", "--out", str(out)]
    args += ["--grid-step", "0.02", "--angles", "6", "--views", "2", "--image-size", "160"]
    # Every coarse positive labelled: the default budget of 24 leaves 000 one positive here.
    args += ["--fill-in-budget", "0"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*args, "--no-progress"]) == 0
    return out
