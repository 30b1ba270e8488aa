"""The ``gmd`` command line: run jobs, preview datasets, benchmarks, and the evaluator commands."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

DEFAULT_OUT = "gmd-dataset"
DEFAULT_DB = "sqlite:///gmd-jobs.db"


def _run_parser(commands) -> None:
    run = commands.add_parser(
        "run",
        help="annotate a corpus into a dataset (local Ray, or a cluster with --address)",
        description="Annotate a corpus of meshes or URDFs into a GMD dataset.",
    )
    run.add_argument("corpus", nargs="?", help="directory of meshes/URDFs, or a manifest file")
    run.add_argument("--demo", action="store_true", help="use the bundled pybullet_data demo set")
    run.add_argument(
        "--out", default=DEFAULT_OUT, help=f"dataset directory (default {DEFAULT_OUT})"
    )
    run.add_argument("--workers", type=int, default=None, help="local Ray CPUs (default: all)")
    run.add_argument("--address", default=None, help="existing Ray cluster, e.g. ray://head:10001")
    _add_job_options(run)
    run.add_argument("--cache-dir", default=None, help="preparation cache (~/.cache/gmd)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(handler=_cmd_run)


def _add_job_options(parser) -> None:
    """What determines a job's output, shared by ``gmd run`` and ``gmd submit``."""
    parser.add_argument("--shard-size", type=int, default=4, help="objects per shard (default 4)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N objects")
    parser.add_argument("--grid-step", type=float, default=0.005, help="m between centres (0.005)")
    parser.add_argument("--angles", type=int, default=20, help="angles in [-pi/2, pi/2) (20)")
    parser.add_argument("--views", type=int, default=5, help="depth images per object (5)")
    parser.add_argument("--image-size", type=int, default=600, help="image side in pixels (600)")
    parser.add_argument("--target-size", type=float, default=0.12, help="object size in m (0.12)")
    parser.add_argument("--gripper", default="default", help="gripper preset: default, franka")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--evaluator",
        default="default",
        help="evaluator directory, 'default' (the shipped one) or 'provisional' (force "
        "closure and simulated success, no evaluator)",
    )
    parser.add_argument(
        "--exhaustive",
        action="store_true",
        help="compute all 36 metrics for every candidate and keep every candidate",
    )
    parser.add_argument(
        "--metrics",
        default=None,
        metavar="GROUPS",
        help="compute only these groups for every candidate and keep every candidate: "
        "'priori', 'posteriori', 'all' or group names, comma-separated",
    )


def _queue_parsers(commands) -> None:
    submit = commands.add_parser("submit", help="queue a job in the job store for a coordinator")
    submit.add_argument("corpus", nargs="?", help="directory of meshes/URDFs, or a manifest file")
    submit.add_argument("--demo", action="store_true", help="the bundled demo corpus")
    submit.add_argument("--out", required=True, help="dataset directory (shared storage)")
    submit.add_argument("--db", default=None, help=f"job store URL (default {DEFAULT_DB})")
    _add_job_options(submit)
    submit.set_defaults(handler=_cmd_submit)
    coordinator = commands.add_parser(
        "coordinator", help="run queued jobs from the job store on Ray (long-running)"
    )
    coordinator.add_argument("--db", default=None, help=f"job store URL (default {DEFAULT_DB})")
    coordinator.add_argument("--workers", type=int, default=None, help="local Ray CPUs")
    coordinator.add_argument("--address", default=None, help="existing Ray cluster")
    coordinator.add_argument("--cache-dir", default=None, help="preparation cache")
    coordinator.add_argument("--poll", type=float, default=1.0, help="seconds between polls")
    coordinator.add_argument("--once", action="store_true", help="exit when the queue is empty")
    coordinator.set_defaults(handler=_cmd_coordinator)


def _serve_parser(commands) -> None:
    serve = commands.add_parser(
        "serve", help="the REST API (settings from GMD_* variables or GMD_CONFIG)"
    )
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--config", default=None, help="YAML settings file")
    serve.set_defaults(handler=_cmd_serve)


def _cmd_serve(args) -> int:
    import uvicorn

    from gmd.services.api import create_app
    from gmd.services.settings import load_settings

    settings = load_settings(args.config)  # fails here, with its message, if incomplete
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info")
    return 0


def _pull_parser(commands) -> None:
    pull = commands.add_parser("pull", help="download a job's committed shards from the API")
    pull.add_argument("api_url", help="the API, e.g. http://factory:8000")
    pull.add_argument("job_id")
    pull.add_argument("--out", required=True, help="local dataset folder (resumes if present)")
    pull.set_defaults(handler=_cmd_pull)


def _cmd_pull(args) -> int:
    import httpx

    from gmd.services.pull import PullError, pull

    try:
        summary = pull(args.api_url, args.job_id, args.out)
    except (PullError, httpx.HTTPError) as error:
        raise ValueError(str(error)) from error
    print(json.dumps(summary, indent=2))
    return 0


def _store(url: str | None):
    from gmd.services.store import JobStore

    store = JobStore(url or os.environ.get("GMD_DATABASE_URL") or DEFAULT_DB)
    store.migrate()
    return store


def _cmd_submit(args) -> int:
    from gmd.services.coordinator import submit_job

    if args.demo == bool(args.corpus):
        raise ValueError("give a CORPUS path or --demo (one of them)")
    corpus = "demo" if args.demo else str(Path(args.corpus).resolve())
    job_id = submit_job(_store(args.db), corpus, args.out, _params_from_args(args), args.limit)
    print(json.dumps({"job_id": job_id, "state": "queued"}))
    return 0


def _cmd_coordinator(args) -> int:
    import signal
    import socket

    def stop(signum, frame):
        # SIGTERM (docker stop, a pod's shutdown) exits like Ctrl-C: Ray is shut down and
        # the running job stays "running" for the next coordinator to resume.
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    from gmd.services.coordinator import serve_jobs

    name = f"{socket.gethostname()}:{os.getpid()}"
    ran = serve_jobs(
        _store(args.db), name, args.workers, args.address, args.cache_dir, args.poll, args.once
    )
    print(json.dumps({"coordinator": name, "jobs_run": ran}))
    return 0


def _preview_parser(commands) -> None:
    preview = commands.add_parser(
        "preview",
        help="draw a dataset's images with their grasps, and per-dataset plots, as PNGs",
        description="Draw a depth image (or a grid of them) with its grasps: positives green, "
        "negatives red; with --plots also label balance, grasps per object and metric "
        "distributions. Prints a JSON summary of the files written.",
    )
    preview.add_argument("dataset", help="dataset directory or fsspec URL")
    preview.add_argument(
        "--out", default="preview.png", help="PNG to write: the image, or the grid with --grid"
    )
    which = preview.add_mutually_exclusive_group()
    which.add_argument(
        "--image", type=int, default=None, help="image number (default: the first with grasps)"
    )
    which.add_argument(
        "--grid",
        type=int,
        default=None,
        metavar="N",
        help="draw a grid of N images spread over shards and objects instead of one image",
    )
    preview.add_argument(
        "--columns", type=int, default=None, help="grid columns (default: about sqrt(N))"
    )
    preview.add_argument(
        "--seed", type=int, default=0, help="which images the grid shows and grasps are drawn"
    )
    preview.add_argument("--max-grasps", type=int, default=25, help="grasps drawn per label")
    preview.add_argument(
        "--plots",
        default=None,
        metavar="DIR",
        help="also write label_balance.png, grasps_per_object.png and "
        "metric_distributions.png into DIR (needs matplotlib)",
    )
    preview.set_defaults(handler=_cmd_preview)


def _bench_parser(commands) -> None:
    bench = commands.add_parser("bench", help="measure speeds; prints JSON")
    kinds = bench.add_subparsers(dest="benchmark", required=True)
    trials = kinds.add_parser(
        "trials", help="per-core speed of contacts and physics trials on demo objects"
    )
    trials.add_argument("--objects", type=int, default=3, help="demo objects (default 3)")
    trials.add_argument("--trials", type=int, default=200, help="trials timed per object")
    trials.add_argument("--seed", type=int, default=0)
    trials.set_defaults(handler=_cmd_bench_trials)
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
    metrics.set_defaults(handler=_cmd_bench_metrics)
    lazy = kinds.add_parser(
        "lazy", help="the lazy evaluator against exhaustive metrics on the same objects"
    )
    lazy.add_argument("--objects", type=int, default=3, help="demo objects (default 3)")
    lazy.add_argument("--grid-step", type=float, default=0.01, help="m (0.01)")
    lazy.add_argument("--angles", type=int, default=10, help="grasp angles (10)")
    lazy.add_argument("--evaluator", default="default", help="evaluator directory")
    lazy.add_argument("--seed", type=int, default=0)
    lazy.set_defaults(handler=_cmd_bench_lazy)
    service = kinds.add_parser(
        "service", help="throughput with 1 and 2 workers, overhead, API latency at 100 rps"
    )
    service.add_argument("--objects", type=int, default=6, help="demo objects (default 6)")
    service.add_argument("--seconds", type=float, default=10.0, help="API load duration")
    service.set_defaults(handler=_cmd_bench_service)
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
    soak.set_defaults(handler=_cmd_bench_soak)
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
    pipeline.add_argument("--grid-step", type=float, default=None, help="m (paper: 0.005)")
    pipeline.add_argument("--angles", type=int, default=None, help="grasp angles (paper: 20)")
    pipeline.add_argument("--seed", type=int, default=0)
    pipeline.add_argument("--out", default=None, help="also write the JSON report here")
    pipeline.set_defaults(handler=_cmd_bench_pipeline)
    quality = kinds.add_parser(
        "quality",
        help="train a grasp network on hybrid, epsilon-only and sim-success-only labels; "
        "test each on unseen objects (needs the train and plots extras)",
    )
    quality.add_argument(
        "--quick", action="store_true", help="4 objects, small images, 2 epochs (CI size)"
    )
    quality.add_argument("--objects", type=int, default=None, help="random_urdfs objects (40)")
    quality.add_argument("--epochs", type=int, default=None, help="training epochs (30)")
    quality.add_argument("--poses", type=int, default=None, help="attempts per test object (10)")
    quality.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds, one split and training run each, pooled (0,1,2; --quick: 0)",
    )
    quality.add_argument("--workers", type=int, default=None, help="CPUs of the local Ray")
    quality.add_argument("--cache-dir", default=None, help="preparation cache directory")
    quality.add_argument(
        "--out", default="quality-report", help="report directory (default quality-report)"
    )
    quality.add_argument("--json", action="store_true", help="print the JSON report")
    quality.set_defaults(handler=_cmd_bench_quality)


def _cmd_bench_pipeline(args) -> int:
    from gmd.services.bench import bench_pipeline

    try:
        cores = tuple(int(c) for c in args.cores.split(","))
    except ValueError:
        raise ValueError(f"--cores takes comma-separated integers, got {args.cores!r}") from None
    if args.objects < 1 or args.workers < 1 or min(cores) < 1:
        raise ValueError("--objects, --workers and every --cores entry must be at least 1")
    report = bench_pipeline(
        args.objects, args.workers, cores, args.exhaustive, args.grid_step, args.angles, args.seed
    )
    text = json.dumps(report, indent=2)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


def _cmd_bench_quality(args) -> int:
    import importlib.util

    missing = [m for m in ("torch", "matplotlib") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(
            f"gmd bench quality needs {' and '.join(missing)}: pip install "
            "'gmd-factory[train,plots]' (CPU PyTorch: add --extra-index-url "
            "https://download.pytorch.org/whl/cpu)"
        )

    from gmd.services.quality import QualityParams, bench_quality, format_table

    params = QualityParams.quick() if args.quick else QualityParams()
    changes = {}
    if args.seeds is not None:
        try:
            changes["seeds"] = tuple(int(seed) for seed in args.seeds.split(","))
        except ValueError:
            raise ValueError(
                f"--seeds takes comma-separated integers, got {args.seeds!r}"
            ) from None
    if args.objects is not None:
        changes["n_objects"] = args.objects
    if args.poses is not None:
        changes["poses"] = args.poses
    if args.epochs is not None:
        changes["net"] = dataclasses.replace(params.net, epochs=args.epochs)
    if any(v is not None and v < 1 for v in (args.objects, args.poses, args.epochs)):
        raise ValueError("--objects, --poses and --epochs must be at least 1")
    params = dataclasses.replace(params, **changes)

    def log(message: str) -> None:
        print(f"[quality] {message}", file=sys.stderr, flush=True)

    report = bench_quality(params, args.out, args.workers, args.cache_dir, log)
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    print(
        f"report: {Path(args.out) / 'quality.json'}, plot: {Path(args.out) / 'quality.png'}",
        file=sys.stderr,
    )
    return 0


def _cmd_bench_soak(args) -> int:
    from gmd.services.bench import bench_soak

    report = bench_soak(args.objects, args.warmup, args.max_growth, args.leak_bytes)
    if not args.samples:
        report.pop("samples")
    print(json.dumps(report, indent=2))
    return 0 if report["flat"] else 1


def _cmd_bench_service(args) -> int:
    from gmd.services.bench import bench_service

    if args.objects < 2 or args.seconds <= 0:
        raise ValueError("--objects must be at least 2 and --seconds positive")
    print(json.dumps(bench_service(args.objects, seconds=args.seconds), indent=2))
    return 0


def _cmd_bench_lazy(args) -> int:
    from gmd.services.bench import bench_lazy

    if args.objects < 1:
        raise ValueError("--objects must be at least 1")
    report = bench_lazy(args.objects, args.grid_step, args.angles, args.evaluator, args.seed)
    print(json.dumps(report, indent=2))
    return 0


def _cmd_bench_metrics(args) -> int:
    from gmd.evaluator.costs import default_costs_path, write_group_costs
    from gmd.services.bench import bench_metrics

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


def _cmd_bench_trials(args) -> int:
    from gmd.services.bench import bench_trials

    if args.objects < 1 or args.trials < 1:
        raise ValueError("--objects and --trials must be at least 1")
    print(json.dumps(bench_trials(args.objects, args.trials, args.seed), indent=2))
    return 0


def _params_from_args(args):
    from gmd.workers.gripper import PRESETS
    from gmd.workers.pipeline import JobParams
    from gmd.workers.preparation import PrepareParams
    from gmd.workers.rendering import CameraParams
    from gmd.workers.sampling import SamplingParams

    if args.gripper not in PRESETS:
        raise ValueError(
            f"unknown gripper preset {args.gripper!r}; choose from {', '.join(PRESETS)}"
        )
    return JobParams(
        gripper=PRESETS[args.gripper],
        sampling=SamplingParams(grid_step=args.grid_step, n_angles=args.angles),
        prepare=PrepareParams(target_size=args.target_size),
        camera=dataclasses.replace(
            CameraParams(), n_views=args.views, width=args.image_size, height=args.image_size
        ),
        seed=args.seed,
        shard_size=args.shard_size,
        groups=_groups_from_args(args),
        evaluator=args.evaluator,
    )


def _groups_from_args(args) -> tuple[str, ...]:
    from gmd.schema.metrics import resolve_groups

    if args.exhaustive and args.metrics:
        raise ValueError("--exhaustive computes every group; --metrics picks some: use one")
    if args.exhaustive:
        return resolve_groups("all")
    if args.metrics is not None:
        groups = resolve_groups(args.metrics)
        if not groups:
            raise ValueError("--metrics names no group")
        return groups
    return ()


def _cmd_run(args) -> int:
    from tqdm import tqdm

    from gmd.services.coordinator import run_job
    from gmd.workers.corpus import demo_corpus, discover_corpus

    if args.demo == bool(args.corpus):
        raise ValueError("give a CORPUS path or --demo (one of them)")
    entries = demo_corpus() if args.demo else discover_corpus(args.corpus)
    if args.limit is not None:
        entries = entries[: max(args.limit, 0)]
    if not entries:
        raise ValueError("--limit leaves no objects to annotate")
    params = _params_from_args(args)
    bar = tqdm(total=len(entries), unit="obj", disable=args.no_progress, dynamic_ncols=True)

    def show(progress) -> None:
        bar.n = progress.done
        bar.set_postfix(
            failed=progress.failed, grasps=progress.grasps, pos=progress.positives, refresh=False
        )
        bar.refresh()

    try:
        progress = run_job(
            entries, args.out, params, args.workers, args.address, args.cache_dir, on_progress=show
        )
    finally:
        bar.close()
    out = Path(args.out).resolve()
    preview = out / "preview.png"
    summary = {
        "dataset": str(out),
        "objects": progress.done,
        "failed": progress.failed,
        "images": progress.images,
        "grasps": progress.grasps,
        "positives": progress.positives,
        "negatives": progress.grasps - progress.positives,
        "shards_committed": progress.shards_committed,
        "shards_already_committed": progress.shards_skipped,
        "shards_failed": progress.shards_failed,
        "seconds": round(progress.elapsed, 1),
    }
    from gmd.schema.preview import draw_preview

    try:
        draw_preview(str(out), preview)
        summary["preview"] = str(preview)
    except LookupError:
        summary["preview"] = None  # nothing was annotated, so nothing to draw
    for error in progress.errors:
        print(f"failed: {error['object_id']}: {error['error']}", file=sys.stderr)
    print(json.dumps(summary, indent=2))
    return 1 if progress.shards_failed else 0


def _cmd_preview(args) -> int:
    from gmd.schema.preview import draw_grid, draw_preview, plot_dataset
    from gmd.schema.reader import open_dataset

    if args.max_grasps < 0:
        raise ValueError("--max-grasps must be at least 0")
    if args.columns is not None and args.grid is None:
        raise ValueError("--columns arranges a grid: give --grid N too")
    dataset = open_dataset(args.dataset)  # once, for the image and the plots
    summary: dict = {"dataset": args.dataset}
    if args.grid is not None:
        grid = draw_grid(dataset, args.out, args.grid, args.columns, args.max_grasps, args.seed)
        summary["grid"] = {
            "path": str(grid.path),
            "columns": grid.columns,
            "images": [dataclasses.asdict(cell) for cell in grid.cells],
        }
    else:
        path = draw_preview(dataset, Path(args.out), args.image, args.max_grasps, args.seed)
        summary["preview"] = str(path)
    if args.plots is not None:
        try:
            summary["plots"] = [str(path) for path in plot_dataset(dataset, args.plots)]
        except ModuleNotFoundError as error:
            # A missing optional package is a user's setup error: one line, not a traceback.
            raise ValueError(str(error)) from error
    print(json.dumps(summary, indent=2))
    return 0


def _export_parser(commands) -> None:
    export = commands.add_parser(
        "export",
        help="write a dataset in the Jacquard or Cornell layout (docs/export.md)",
        description="Write a dataset's images and grasps in the layout existing training code "
        "reads: Jacquard (resampled to 1024x1024) or Cornell (640x480).",
    )
    export.add_argument("dataset", help="dataset directory or fsspec URL")
    export.add_argument("out", help="directory to write; must not exist or be empty")
    export.add_argument("--format", required=True, choices=("jacquard", "cornell"))
    export.add_argument(
        "--size",
        default="default",
        help="canvas WxH or N (square), or 'native' (default: 1024 Jacquard, 640x480 Cornell)",
    )
    export.add_argument(
        "--keep-empty",
        action="store_true",
        help="also write images without a positive grasp (public loaders choke on them)",
    )
    export.add_argument("--no-progress", action="store_true", help="no progress bar")
    export.set_defaults(handler=_cmd_export)


def _verify_parser(commands) -> None:
    verify = commands.add_parser(
        "verify",
        help="check every committed shard against its manifest checksums",
        description="Check each committed shard's files against the sha256 in the manifest. "
        "With --withdraw, damaged shards leave the dataset; running the same `gmd run` again "
        "writes them anew (for a served job: POST /v1/jobs/ID/shards/SHARD/requeue).",
    )
    verify.add_argument("dataset", help="local dataset directory")
    verify.add_argument("--withdraw", action="store_true", help="take damaged shards out")
    verify.set_defaults(handler=_cmd_verify)


def _cmd_verify(args) -> int:
    from gmd.schema.writer import read_manifest, verify_shard, withdraw_shard

    root = Path(args.dataset)
    if not (root / "manifest.json").is_file():
        raise FileNotFoundError(f"no GMD dataset at {root}: manifest.json is missing")
    shards = sorted(read_manifest(root)["shards"])
    damaged = {sid: problems for sid in shards if (problems := verify_shard(root, sid))}
    if args.withdraw:
        for shard_id in damaged:
            withdraw_shard(root, shard_id)
    summary = {"dataset": str(root.resolve()), "shards": len(shards), "damaged": damaged}
    summary["withdrawn"] = sorted(damaged) if args.withdraw else []
    print(json.dumps(summary, indent=2))
    return 1 if damaged else 0


def _cmd_export(args) -> int:
    from gmd.schema.export import export_dataset

    summary = export_dataset(
        args.dataset,
        args.format,
        args.out,
        args.size,
        skip_empty=not args.keep_empty,
        progress=not args.no_progress,
    )
    print(json.dumps(summary, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gmd", description="GMD Factory: planar grasp datasets from object meshes."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    _run_parser(commands)
    _preview_parser(commands)
    _export_parser(commands)
    _verify_parser(commands)
    _bench_parser(commands)
    _queue_parsers(commands)
    _serve_parser(commands)
    _pull_parser(commands)
    from gmd.services.evaluator_cli import register

    register(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print(
            "interrupted; committed shards are kept, run the same command to resume",
            file=sys.stderr,
        )
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, LookupError) as error:
        # User errors get one line, not a traceback.
        print(f"gmd {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"gmd {args.command}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    code = main()
    # os._exit skips interpreter teardown (slow with EGL and PyBullet loaded), and with it
    # Ray's atexit shutdown: stop the local Ray here, or its agents outlive us.
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        sys.modules["ray"].shutdown()
    os._exit(code)
