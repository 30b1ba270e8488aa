"""Helpers that several test files import: generated meshes, service settings, a quick job."""

from __future__ import annotations


def box_on_table(extents=(0.04, 0.06, 0.05)):
    """A box of the given size resting on the table, centred in xy."""
    import trimesh

    box = trimesh.creation.box(extents)
    box.apply_translation([0, 0, extents[2] / 2])
    return box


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
