"""Measured cost per candidate of each metric group, as the evaluator's cost model reads it.

``gmd bench metrics`` measures the costs on demo objects and writes ``group_costs.json``
next to this module; a trained evaluator copies the costs it was trained with into its own
manifest.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gmd.schema.files import atomic_write_json
from gmd.schema.metrics import GROUP_SPECS


def default_costs_path() -> Path:
    return Path(__file__).with_name("group_costs.json")


def load_group_costs(path: str | Path | None = None) -> dict[str, float]:
    """Median seconds per candidate of every metric group.

    Raises
    ------
    FileNotFoundError, ValueError : no cost file, or one that lacks a group
    """
    path = Path(path) if path else default_costs_path()
    if not path.exists():
        raise FileNotFoundError(f"no group costs at {path}; run `gmd bench metrics` first")
    costs = json.loads(path.read_text())["seconds_per_candidate"]
    missing = set(GROUP_SPECS) - set(costs)
    if missing:
        raise ValueError(f"{path} lacks costs for {', '.join(sorted(missing))}")
    return {group: float(costs[group]) for group in GROUP_SPECS}


def write_group_costs(report: dict[str, Any], path: str | Path) -> Path:
    """Write the medians of a ``bench_metrics`` report atomically; returns the path."""
    path = Path(path)
    payload = {
        "seconds_per_candidate": {g: report["groups"][g]["median"] for g in GROUP_SPECS},
        "measured": {k: report[k] for k in ("date", "machine", "ray_backend", "command")},
        "objects": [row["object"] for row in report["objects"]],
    }
    return atomic_write_json(path, payload)
