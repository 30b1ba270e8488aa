"""``gmd bench scenes``'s options (light: the benchmark itself is imported when it runs)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path


def add_parser(kinds) -> None:
    parser = kinds.add_parser(
        "scenes",
        help="the same objects labelled alone and in cluttered scenes: CPU per object, "
        "positives, the judge's acceptance among neighbours, the geometry of the approach",
    )
    parser.add_argument("--out", required=True, help="folder for the corpora, datasets, report")
    parser.add_argument("--corpus", help="experiment corpus spec (default realistic:24:5)")
    parser.add_argument("--scene-objects", help="MIN:MAX objects a scene holds (default 3:5)")
    parser.add_argument("--scenes", type=int, help="scenes to make (default 12)")
    parser.add_argument("--judged", type=int, help="positives judged per scene and per object")
    parser.add_argument("--evaluator", help="the evaluator both jobs label with (default)")
    parser.add_argument(
        "--operating-point", help="the jobs' fine verdict: votes, precision, training (default)"
    )
    parser.add_argument(
        "--without-neighbours",
        action="store_true",
        default=None,
        help="also judge each scene positive with its neighbours taken away",
    )
    parser.add_argument("--workers", type=int, help="CPUs of the local Ray (default all)")
    parser.add_argument("--cache-dir", help="preparation and decomposition cache")
    parser.add_argument("--quick", action="store_true", help="six objects, two scenes (CI)")
    parser.set_defaults(handler=run_command)


def run_command(args) -> int:
    from gmd.benchmarks.scenes import ScenesParams, bench_scenes
    from gmd.services.output import result_stream
    from gmd.services.settings import load_settings

    params = ScenesParams.quick() if args.quick else ScenesParams()
    changes = {
        name: getattr(args, name)
        for name in (
            "corpus",
            "scene_objects",
            "scenes",
            "judged",
            "evaluator",
            "operating_point",
            "without_neighbours",
        )
        if getattr(args, name) is not None
    }
    params = dataclasses.replace(params, **changes)
    cache_dir = args.cache_dir or str(load_settings().cache_dir)

    def log(message: str) -> None:
        print(f"[scenes] {message}", file=sys.stderr, flush=True)

    with result_stream() as result:  # its jobs run on a Ray in this process
        report = bench_scenes(params, args.out, args.workers, cache_dir, log)
        (Path(args.out) / "scenes.json").write_text(json.dumps(report, indent=2))
        print(json.dumps(report, indent=2), file=result)
    return 0
