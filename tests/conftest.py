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


@pytest.fixture(scope="session")
def small_dataset(ray_session, tmp_path_factory):
    """A real dataset made by ``gmd run``: two demo objects, one shard each, two views of
    160 px, labelled by the shipped evaluator. Shared read-only by the consumer tests."""
    import contextlib
    import io

    from gmd.services.cli import main

    out = tmp_path_factory.mktemp("small") / "dataset"
    args = ["run", "--demo", "--limit", "2", "--shard-size", "1", "--out", str(out)]
    args += ["--grid-step", "0.01", "--angles", "8", "--views", "2", "--image-size", "160"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*args, "--no-progress"]) == 0
    return out


def service_settings(root, token, **api):
    """Settings of an API and job store living under ``root``: a SQLite store, a data root,
    the bearer ``token`` and any other API settings (rate limits, upload size)."""
    from gmd.services.settings import ApiSettings, Settings
    from gmd.services.store import sqlite_url

    return Settings(
        database_url=sqlite_url(root / "jobs.db"),
        data_root=root / "data",
        api=ApiSettings(token=token, **api),
    )


# A job request the API accepts and a coordinator finishes in seconds: two demo objects on a
# coarse grid, one small view each, provisional labels.
QUICK_JOB = {
    "corpus": "demo",
    "limit": 2,
    "grid_step": 0.03,
    "angles": 4,
    "views": 1,
    "image_size": 64,
    "shard_size": 1,
    "evaluator": "provisional",
}
