"""Shared fixtures: one local Ray for the session, a private preparation cache, test meshes."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")


@pytest.fixture(scope="session")
def ray_session():
    import ray

    ray.init(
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


def box_on_table(extents=(0.04, 0.06, 0.05)):
    """A box of the given size resting on the table, centred in xy."""
    import trimesh

    box = trimesh.creation.box(extents)
    box.apply_translation([0, 0, extents[2] / 2])
    return box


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
