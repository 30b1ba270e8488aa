"""``gmd bench quality --scenes``'s options (light: the experiment is imported when it runs)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any


def add_scene_options(parser) -> None:
    parser.add_argument(
        "--scenes",
        action="store_true",
        help="the clutter test instead: detectors trained on scenes and on single objects "
        "clear the same unseen scenes (objects cleared per attempt)",
    )
    parser.add_argument(
        "--scene-objects", default=None, help="with --scenes: MIN:MAX objects a scene holds (3:5)"
    )
    parser.add_argument(
        "--test-scenes", type=int, default=None, help="with --scenes: test scenes per seed (30)"
    )
    parser.add_argument(
        "--train-scenes",
        type=int,
        default=None,
        help="with --scenes: training scenes (default: each training object in two)",
    )

    parser.add_argument(
        "--anywhere",
        action="store_true",
        help="with --scenes: take a detector's best grasp over the whole image, not only "
        "on the pixels above the table (the first run's protocol)",
    )


def run_scenes(args, params, cache_dir: str, result) -> int:
    """The clutter experiment with the quality experiment's ``params``; its table to
    ``result``, or the JSON report with ``--json``."""
    import json

    from gmd.benchmarks.clear_table import ClearTableParams
    from gmd.benchmarks.quality_scenes import bench_quality_scenes

    clear = ClearTableParams.quick() if args.quick else ClearTableParams()
    changes: dict[str, Any] = {
        name: getattr(args, name)
        for name in ("scene_objects", "test_scenes", "train_scenes")
        if getattr(args, name) is not None
    }
    clear = dataclasses.replace(clear, **changes, on_objects=not args.anywhere)

    def log(message: str) -> None:
        print(f"[quality --scenes] {message}", file=sys.stderr, flush=True)

    report = bench_quality_scenes(params, clear, args.out, args.workers, cache_dir, log)
    print(json.dumps(report, indent=2) if args.json else clearing_table(report), file=result)
    print(f"report: {Path(args.out) / 'quality-scenes.json'}", file=sys.stderr)
    return 0


def clearing_table(report: dict[str, Any]) -> str:
    """The report's figures as text: each name's clearing, the paired tests, the goals."""
    clearing = report["clearing"]
    lines = [
        f"clear the table: {clearing['scenes']} test scenes, judge's domain",
        f"{'name':14s} {'cleared':>8s} {'attempts':>9s} {'per attempt':>12s} {'95 % CI':>14s}",
    ]
    for name, rate in clearing["rates"].items():
        low, high = rate["interval_95"]
        lines.append(
            f"{name:14s} {rate['cleared']:8d} {rate['attempts']:9d} "
            f"{100 * rate['cleared_per_attempt']:11.1f}% {100 * low:6.1f}-{100 * high:5.1f}%"
        )
    for pair, test in clearing["paired"].items():
        lines.append(f"{pair}: {test['wins']}-{test['losses']} (p = {test['sign_test_p']:.3g})")
    lines += [
        f"goal {'met' if met else 'NOT met'}: {goal}" for goal, met in report["goals"].items()
    ]
    return "\n".join(lines)
