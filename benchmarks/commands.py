"""The ``gmd bench`` sub-commands: each parses its options and calls its benchmark, imported
only when it runs (some need the optional PyTorch and matplotlib)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

from gmd.benchmarks import scenes_command
from gmd.benchmarks.quality_scenes_command import add_scene_options, run_scenes
from gmd.services.job_options import add_job_options, spec_from_args


def register(commands) -> None:
    """Add ``gmd bench`` and its sub-commands to the CLI's sub-parsers."""
    bench = commands.add_parser("bench", help="measure speeds; prints JSON")
    kinds = bench.add_subparsers(dest="benchmark", required=True)
    _trials_parser(kinds)
    _metrics_parser(kinds)
    _lazy_parser(kinds)
    _service_parser(kinds)
    _soak_parser(kinds)
    _pipeline_parser(kinds)
    _quality_parser(kinds)
    _approach_parser(kinds)
    _corpus_parser(kinds)
    _fill_in_parser(kinds)
    scenes_command.add_parser(kinds)


def _trials_parser(kinds) -> None:
    trials = kinds.add_parser(
        "trials", help="per-core speed of contacts and physics trials on demo objects"
    )
    trials.add_argument("--objects", type=int, default=3, help="demo objects (default 3)")
    trials.add_argument("--trials", type=int, default=200, help="trials timed per object")
    trials.add_argument("--seed", type=int, default=0)
    trials.set_defaults(handler=_trials)


def _trials(args) -> int:
    from gmd.benchmarks.trials import bench_trials

    if args.objects < 1 or args.trials < 1:
        raise ValueError("--objects and --trials must be at least 1")
    print(json.dumps(bench_trials(args.objects, args.trials, args.seed), indent=2))
    return 0


def _approach_parser(kinds) -> None:
    approach = kinds.add_parser(
        "approach",
        help="a dataset's positives a top-down hand cannot reach, and its invalid trials",
    )
    approach.add_argument("dataset", help="dataset directory (any schema version)")
    approach.add_argument("--cache-dir", default=None, help="preparation cache root")
    approach.add_argument("--json", action="store_true", help="print the per-object report too")
    approach.set_defaults(handler=_approach)


def _approach(args) -> int:
    from gmd.benchmarks.approach import bench_approach

    report = bench_approach(args.dataset, Path(args.cache_dir) if args.cache_dir else None)
    if not args.json:
        report.pop("objects")
    print(json.dumps(report, indent=2))
    return 0


def _metrics_parser(kinds) -> None:
    metrics = kinds.add_parser(
        "metrics", help="cost per candidate of each metric group on demo objects"
    )
    metrics.add_argument("--objects", type=int, default=3, help="demo objects (default 3)")
    metrics.add_argument("--seed", type=int, default=0)
    metrics.add_argument(
        "--out",
        default=None,
        help="where to write the group costs (default: the evaluator's group_costs.json)",
    )
    metrics.add_argument("--json", action="store_true", help="print the full JSON report")
    metrics.set_defaults(handler=_metrics)


def _metrics(args) -> int:
    from gmd.benchmarks.metrics import bench_metrics
    from gmd.evaluator.costs import default_costs_path, write_group_costs

    if args.objects < 1:
        raise ValueError("--objects must be at least 1")
    report = bench_metrics(args.objects, args.seed)
    out = write_group_costs(report, args.out or default_costs_path())
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"ray casting: {report['ray_backend']}; {len(report['objects'])} objects")
        print(f"{'group':15s} {'s/candidate':>12s} {'spread (min-max)':>24s}")
        for group, cost in report["groups"].items():
            low, high = cost["range"]
            print(f"{group:15s} {cost['median']:12.3g} {low:11.3g} - {high:<11.3g}")
        eps = report["epsilon"]
        print(
            f"epsilon: batched {eps['batched_s_per_grasp']:.3g} s/grasp, qhull loop "
            f"{eps['hull_s_per_grasp']:.3g} s/grasp, {eps['speedup']:.1f}x"
        )
    print(f"group costs written to {out}", file=sys.stderr)
    return 0


def _lazy_parser(kinds) -> None:
    lazy = kinds.add_parser(
        "lazy", help="the lazy evaluator against exhaustive metrics on the same objects"
    )
    lazy.add_argument("--objects", type=int, default=3, help="demo objects (default 3)")
    lazy.add_argument("--first", type=int, default=0, help="first demo object (0)")
    add_job_options(
        lazy,
        only=("grid_step", "angles", "evaluator", "seed", "fill_in_budget"),
        defaults={"grid_step": 0.01, "angles": 10},
    )
    lazy.set_defaults(handler=_lazy)


def _lazy(args) -> int:
    from gmd.benchmarks.lazy import bench_lazy

    if args.objects < 1:
        raise ValueError("--objects must be at least 1")
    spec = spec_from_args(args)
    report = bench_lazy(
        args.objects,
        spec.grid_step,
        spec.angles,
        spec.evaluator,
        spec.seed,
        args.first,
        spec.fill_in_budget,
    )
    print(json.dumps(report, indent=2))
    return 0


def _service_parser(kinds) -> None:
    service = kinds.add_parser(
        "service", help="throughput with 1 and 2 workers, overhead, API latency at 100 rps"
    )
    service.add_argument(
        "--objects", type=int, default=24, help="random_urdfs objects (default 24)"
    )
    add_job_options(service, only=("grid_step", "angles", "shard_size"))
    service.add_argument("--seconds", type=float, default=10.0, help="API load duration")
    service.add_argument(
        "--modes",
        default="service,one-shot",
        help="how jobs meet Ray: 'service' (a running cluster and coordinator, its first job "
        "and the next), 'one-shot' (gmd run); comma-separated (service,one-shot)",
    )
    service.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="runs of each worker count, in the order 1, 2, 2, 1, ..., pooled (1)",
    )
    service.add_argument(
        "--ceiling-rounds",
        type=int,
        default=3,
        help="rounds of one process alone and two side by side, before the jobs and after, "
        "for the machine's own ceiling on the speedup; 0 skips it (3)",
    )
    service.set_defaults(handler=_service)


def _service(args) -> int:
    from gmd.benchmarks.service import bench_service

    if args.objects < 2 or args.seconds <= 0 or args.rounds < 1 or args.ceiling_rounds < 0:
        raise ValueError(
            "--objects must be at least 2, --seconds positive, --rounds 1 or more, "
            "--ceiling-rounds 0 or more"
        )
    modes = tuple(mode.strip() for mode in args.modes.split(",") if mode.strip())
    spec = spec_from_args(args)
    report = bench_service(
        args.objects,
        spec.grid_step,
        spec.angles,
        args.seconds,
        spec.shard_size,
        modes,
        args.rounds,
        args.ceiling_rounds,
    )
    print(json.dumps(report, indent=2))
    return 0


def _soak_parser(kinds) -> None:
    soak = kinds.add_parser(
        "soak", help="worker RSS over a long run of objects, and whether it grows"
    )
    soak.add_argument("--objects", type=int, default=500, help="objects annotated (500)")
    soak.add_argument("--warmup", type=int, default=100, help="objects before the trend (100)")
    soak.add_argument(
        "--max-growth", type=float, default=10.0, help="MB per 100 objects allowed (10)"
    )
    soak.add_argument(
        "--leak-bytes", type=int, default=0, help="leak this much per object on purpose"
    )
    soak.add_argument("--samples", action="store_true", help="print every RSS sample")
    soak.set_defaults(handler=_soak)


def _soak(args) -> int:
    from gmd.benchmarks.soak import bench_soak

    report = bench_soak(args.objects, args.warmup, args.max_growth, args.leak_bytes)
    if not args.samples:
        report.pop("samples")
    print(json.dumps(report, indent=2))
    return 0 if report["flat"] else 1


def _pipeline_parser(kinds) -> None:
    pipeline = kinds.add_parser(
        "pipeline",
        help="CPU-seconds per object and per stage at the paper's density, trials, memory, "
        "lazy against exhaustive, and the cost of a 20,000-object corpus",
    )
    pipeline.add_argument("--objects", type=int, default=5, help="demo objects (default 5)")
    pipeline.add_argument("--workers", type=int, default=2, help="processes at a time (2)")
    pipeline.add_argument(
        "--cores", default="2,16,64,256", help="core counts to project to (2,16,64,256)"
    )
    pipeline.add_argument(
        "--exhaustive",
        action="store_true",
        help="also measure exhaustive mode (all 36 metrics for every grasp; about 850 "
        "CPU-s per object) instead of estimating it",
    )
    add_job_options(pipeline, only=("grid_step", "angles", "seed"))
    pipeline.add_argument(
        "--baseline",
        type=int,
        default=0,
        metavar="N",
        help="also run the first N objects with the full protocol (every coarse positive, "
        "all noisy trials), side by side",
    )
    pipeline.add_argument("--out", default=None, help="also write the JSON report here")
    pipeline.set_defaults(handler=_pipeline)


def _pipeline(args) -> int:
    from gmd.benchmarks.pipeline import bench_pipeline
    from gmd.schema.files import atomic_write_json

    try:
        cores = tuple(int(c) for c in args.cores.split(","))
    except ValueError:
        raise ValueError(f"--cores takes comma-separated integers, got {args.cores!r}") from None
    if args.objects < 1 or args.workers < 1 or min(cores) < 1:
        raise ValueError("--objects, --workers and every --cores entry must be at least 1")
    spec = spec_from_args(args)
    report = bench_pipeline(
        args.objects,
        args.workers,
        cores,
        args.exhaustive,
        spec.grid_step,
        spec.angles,
        spec.seed,
        min(args.baseline, args.objects),
    )
    if args.out:
        atomic_write_json(args.out, report)
    print(json.dumps(report, indent=2))
    return 0


def _corpus_parser(kinds) -> None:
    corpus = kinds.add_parser(
        "corpus",
        help="random_urdfs as one job through a coordinator: wall time, rate, failures, "
        "memory per worker, dataset size, projection to the paper's corpus",
    )
    corpus.add_argument("--count", type=int, default=1000, help="first N objects (1000: all)")
    corpus.add_argument("--workers", type=int, default=2, help="Ray workers (2)")
    corpus.add_argument("--out", default=None, help="keep the dataset here")
    add_job_options(corpus, only=("grid_step", "angles"))
    corpus.add_argument("--report", default=None, help="also write the JSON report here")
    corpus.set_defaults(handler=_corpus)


def _corpus(args) -> int:
    from gmd.benchmarks.corpus_run import bench_corpus
    from gmd.schema.files import atomic_write_json
    from gmd.workers.params import JobParams

    if args.count < 1 or args.workers < 1:
        raise ValueError("--count and --workers must be at least 1")
    params = JobParams(spec_from_args(args))
    report = bench_corpus(args.count, args.workers, args.out, params)
    if args.report:
        atomic_write_json(args.report, report)
    print(json.dumps(report, indent=2))
    return 0 if report["job"]["state"] == "succeeded" else 1


def _quality_parser(kinds) -> None:
    quality = kinds.add_parser(
        "quality",
        help="train a grasp network on hybrid (training and precision points), epsilon-only "
        "and sim-success-only labels of the same grasps; test each on unseen objects of three "
        "size families in two simulators (needs the train and plots extras)",
    )
    quality.add_argument("--quick", action="store_true", help="6 objects, 2 epochs (CI size)")
    quality.add_argument(
        "--train-corpus",
        default=None,
        help="training objects: a directory, a manifest, demo, household, reference, "
        "random_urdfs:FIRST:COUNT or a generated kind KIND:COUNT:SEED, joined by + "
        "(adversarial:50:1+realistic:50:3+random_urdfs:200:120)",
    )
    quality.add_argument(
        "--test-corpus",
        default=None,
        help="unseen test objects, as --train-corpus (adversarial:15:2+realistic:20:4+"
        "household); 'split' holds out a quarter of the training corpus instead",
    )
    quality.add_argument("--epochs", type=int, default=None, help="training epochs (30)")
    quality.add_argument(
        "--poses", type=int, default=None, help="test images per test object and seed (8)"
    )
    quality.add_argument(
        "--label-sample",
        type=int,
        default=None,
        help="grasps the judge labels per label cell for the label-level comparison (40)",
    )
    quality.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds, one split and training run each, pooled (0,1,2; --quick: 0)",
    )
    quality.add_argument(
        "--policies",
        default=None,
        help="comma-separated label policies to train a network on, of hybrid, "
        "hybrid_precision, epsilon, sim_success (all four); all four are compared at the "
        "label level regardless",
    )
    quality.add_argument(
        "--fill-in-budget",
        type=int,
        default=None,
        help="the annotation job's fill-in budget per object (48)",
    )
    quality.add_argument("--workers", type=int, default=None, help="CPUs of the local Ray")
    quality.add_argument("--cache-dir", default=None, help="preparation cache directory")
    quality.add_argument(
        "--out", default="quality-report", help="report directory (default quality-report)"
    )
    quality.add_argument("--json", action="store_true", help="print the JSON report")
    add_scene_options(quality)
    quality.set_defaults(handler=_quality)


def _quality(args) -> int:
    missing = [m for m in ("torch", "matplotlib") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(
            f"gmd bench quality needs {' and '.join(missing)}: pip install "
            "'gmd-factory[train,plots]' (CPU PyTorch: add --extra-index-url "
            "https://download.pytorch.org/whl/cpu)"
        )
    from gmd.benchmarks.quality import bench_quality
    from gmd.benchmarks.quality_params import QualityParams
    from gmd.benchmarks.quality_report import format_table
    from gmd.services.output import result_stream
    from gmd.services.settings import load_settings

    params = QualityParams.quick() if args.quick else QualityParams()
    changes: dict[str, Any] = {}
    if args.seeds is not None:
        try:
            changes["seeds"] = tuple(int(seed) for seed in args.seeds.split(","))
        except ValueError:
            raise ValueError(
                f"--seeds takes comma-separated integers, got {args.seeds!r}"
            ) from None
    if args.train_corpus is not None:
        changes["train_corpus"] = args.train_corpus
    if args.test_corpus is not None:
        changes["test_corpus"] = None if args.test_corpus == "split" else args.test_corpus
    if args.policies is not None:
        changes["trained"] = tuple(p.strip() for p in args.policies.split(",") if p.strip())
    for name in ("poses", "fill_in_budget", "label_sample"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.epochs is not None:
        changes["net"] = dataclasses.replace(params.net, epochs=args.epochs)
    if any(v is not None and v < 1 for v in (args.poses, args.epochs, args.label_sample)):
        raise ValueError("--poses, --epochs and --label-sample must be at least 1")
    params = dataclasses.replace(params, **changes)

    def log(message: str) -> None:
        print(f"[quality] {message}", file=sys.stderr, flush=True)

    cache_dir = args.cache_dir or str(load_settings().cache_dir)
    with result_stream() as result:  # its jobs run on a Ray in this process
        if args.scenes:
            return run_scenes(args, params, cache_dir, result)
        report = bench_quality(params, args.out, args.workers, cache_dir, log)
        print(json.dumps(report, indent=2) if args.json else format_table(report), file=result)
    print(
        f"report: {Path(args.out) / 'quality.json'}, plot: {Path(args.out) / 'quality.png'}",
        file=sys.stderr,
    )
    return 0


def _fill_in_parser(kinds) -> None:
    fill_in = kinds.add_parser(
        "fill-in",
        help="fill-in strategies and operating points side by side: positives kept, CPU-s "
        "per positive, the judge's confirmations",
        description="random_urdfs FIRST to FIRST+COUNT-1 (unseen by the shipped evaluator "
        "from 100 up), each object under every configuration in the same worker, at the job's "
        "defaults (the paper's density).",
    )
    fill_in.add_argument("--first", type=int, default=100, help="first random_urdfs object (100)")
    fill_in.add_argument("--count", type=int, default=20, help="objects (20)")
    fill_in.add_argument("--budget", type=int, default=24, help="fill-in budget (24)")
    fill_in.add_argument(
        "--strategies",
        default="even,ranked",
        help="comma-separated FILL_IN[:POINT[:BUDGET]], e.g. even:votes:24,ranked:training:96 "
        "(even,ranked)",
    )
    fill_in.add_argument(
        "--operating-point", default="votes", help="votes, precision or training (votes)"
    )
    fill_in.add_argument(
        "--judge",
        type=int,
        default=0,
        metavar="N",
        help="the judge attempts up to N kept positives and N negatives per object and "
        "configuration (0: none)",
    )
    fill_in.add_argument(
        "--judge-probe",
        type=int,
        default=0,
        metavar="K",
        help="the judge also attempts K of each object's coarse positives, to count the "
        "objects where it finds a positive at all (0: none)",
    )
    fill_in.add_argument("--workers", type=int, default=2, help="processes at a time (2)")
    fill_in.add_argument("--grid-step", type=float, default=None, help="metres (job default)")
    fill_in.add_argument("--angles", type=int, default=None, help="angles (job default)")
    fill_in.add_argument("--out", default=None, help="also write the JSON report here")
    fill_in.set_defaults(handler=_fill_in)


def _fill_in(args) -> int:
    from gmd.benchmarks.fill_in import bench_fill_in
    from gmd.schema.files import atomic_write_json

    strategies = tuple(s for s in args.strategies.split(",") if s)
    if not strategies:
        raise ValueError("--strategies names at least one configuration")
    if (
        args.count < 1
        or args.workers < 1
        or args.budget < 1
        or min(args.judge, args.judge_probe) < 0
    ):
        raise ValueError(
            "--count, --workers and --budget must be at least 1, --judge and --judge-probe at "
            "least 0"
        )
    report = bench_fill_in(
        args.first,
        args.count,
        args.budget,
        strategies,
        args.workers,
        grid_step=args.grid_step,
        angles=args.angles,
        operating_point=args.operating_point,
        judge_sample=args.judge,
        judge_probe=args.judge_probe,
    )
    if args.out:
        atomic_write_json(Path(args.out), report)
    print(json.dumps(report, indent=2))
    return 0
