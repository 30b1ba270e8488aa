"""The evaluator's commands: ``gmd expert-set``, ``gmd train-evaluator``, ``gmd evaluator``."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from gmd.services.job_options import add_job_options, corpus_spec, spec_from_args


def register(commands) -> None:
    expert = commands.add_parser("expert-set", help="build or import expert sets")
    kinds = expert.add_subparsers(dest="expert_command", required=True)
    reference = kinds.add_parser(
        "reference",
        help="the automatic reference set of a corpus, labelled by the independent MuJoCo "
        "judge (not human labels)",
    )
    reference.add_argument(
        "corpus",
        nargs="?",
        help="directory of meshes/URDFs, a manifest, or 'reference' (the shipped set's objects)",
    )
    reference.add_argument("--demo", action="store_true", help="the bundled demo corpus")
    reference.add_argument("--out", required=True, help="Parquet file to write")
    reference.add_argument(
        "--pool", type=int, default=80, help="grasps per object given all 36 metrics (80)"
    )
    reference.add_argument(
        "--attempts", type=int, default=20, help="the judge's noisy attempts per grasp (20)"
    )
    reference.add_argument("--workers", type=int, default=None, help="local Ray CPUs")
    reference.add_argument("--address", default=None, help="existing Ray cluster")
    add_job_options(
        reference, only=("limit", "grid_step", "angles", "seed", "scene_objects", "scenes")
    )
    reference.add_argument("--cache-dir", default=None)
    reference.set_defaults(handler=_cmd_reference)

    imported = kinds.add_parser("import", help="check a CSV or Parquet of expert labels")
    imported.add_argument("file", help="CSV or Parquet with object_id, x, y, z, phi, label")
    imported.add_argument("--out", required=True, help="expert-set Parquet to write")
    imported.set_defaults(handler=_cmd_import)

    merge = kinds.add_parser(
        "merge",
        help="a reference set with labelled sets taking precedence on the grasps they cover",
    )
    merge.add_argument("base", help="expert set, usually a reference set")
    merge.add_argument("overrides", nargs="+", help="expert sets whose labels win (in order)")
    merge.add_argument("--out", required=True, help="expert-set Parquet to write")
    merge.set_defaults(handler=_cmd_merge)

    labels = kinds.add_parser(
        "labels", help="export the labelling page's labels of a pool as an expert set"
    )
    labels.add_argument("pool", help="pool name (reference-demo, or a file in DATA_ROOT/pools)")
    labels.add_argument("--out", required=True, help="expert-set Parquet to write")
    labels.add_argument(
        "--database",
        default=None,
        help="the API's job store URL (default: the settings', $GMD_DATABASE_URL, else "
        "sqlite:///gmd-jobs.db)",
    )
    labels.add_argument(
        "--data-root",
        default=None,
        help="the API's data root, where pools/ lies (default: the settings', "
        "$GMD_DATA_ROOT, else gmd-data)",
    )
    labels.set_defaults(handler=_cmd_labels)

    train = commands.add_parser("train-evaluator", help="train both stages on an expert set")
    train.add_argument("expert_set", help="expert-set Parquet with the 36 metrics")
    train.add_argument("--out", required=True, help="evaluator directory to write")
    _training_options(train)
    train.set_defaults(handler=_cmd_train)

    evaluator = commands.add_parser("evaluator", help="inspect and compare evaluators")
    actions = evaluator.add_subparsers(dest="evaluator_command", required=True)
    report = actions.add_parser(
        "report", help="coarse, fine, epsilon-only and sim-success-only on held-out objects"
    )
    report.add_argument(
        "expert_set", nargs="?", default=None, help="expert set (default: the shipped reference)"
    )
    report.add_argument("--test-fraction", type=float, default=0.3, help="objects held out")
    report.add_argument("--json", action="store_true", help="print JSON only")
    report.add_argument(
        "--train-on",
        choices=("all", "single", "scenes"),
        default="all",
        help="train on the training objects' rows alone (single), in scenes, or both (all)",
    )
    _training_options(report)
    report.set_defaults(handler=_cmd_report)
    show = actions.add_parser("show", help="print an evaluator's manifest (verified)")
    show.add_argument("directory", nargs="?", default="default")
    show.set_defaults(handler=_cmd_show)
    install = actions.add_parser(
        "install",
        help="register an evaluator directory under a name that API jobs may use",
        description="Verify an evaluator directory and copy it into the data root's "
        "evaluators/ folder under NAME. Jobs submitted over the API name evaluators; they "
        "never pass a path.",
    )
    install.add_argument("directory", help="evaluator directory (gmd train-evaluator --out)")
    install.add_argument("--name", required=True, help="the name jobs will use")
    install.add_argument(
        "--data-root", default=None, help="the service's data root (default: $GMD_DATA_ROOT)"
    )
    install.add_argument("--replace", action="store_true", help="replace one of that name")
    install.set_defaults(handler=_cmd_install)
    listed = actions.add_parser("list", help="the evaluators jobs may name, verified")
    listed.add_argument(
        "--data-root", default=None, help="the service's data root (default: $GMD_DATA_ROOT)"
    )
    listed.set_defaults(handler=_cmd_list)


def _training_options(parser) -> None:
    parser.add_argument("--omega", type=float, default=0.5, help="cost penalty weight (0.5)")
    parser.add_argument("--recall", type=float, default=0.99, help="coarse target recall")
    parser.add_argument("--precision", type=float, default=0.95, help="fine target precision")
    parser.add_argument("--costs", default=None, help="group costs JSON (gmd bench metrics)")
    parser.add_argument("--seed", type=int, default=0)


def _cmd_reference(args) -> int:
    from gmd.evaluator.decision import PROVISIONAL
    from gmd.services.output import result_stream
    from gmd.services.reference_set import build_reference
    from gmd.services.settings import load_settings
    from gmd.workers.corpus import open_corpus
    from gmd.workers.judge import JudgeParams
    from gmd.workers.params import JobParams

    if args.pool < 10:
        raise ValueError("--pool must be at least 10")
    if args.attempts < 1:
        raise ValueError("--attempts must be at least 1")
    params = JobParams(spec_from_args(args, evaluator=PROVISIONAL))
    entries = open_corpus(corpus_spec(args), limit=params.spec.limit)
    cache_dir = args.cache_dir or str(load_settings().cache_dir)

    def show(result) -> None:
        state = result["status"] if result["status"] != "ok" else "ok"
        print(f"{result['object_id']}: {state} {result.get('error') or ''}", file=sys.stderr)

    judge = JudgeParams(attempts=args.attempts)
    with result_stream() as result:  # its objects run on a Ray in this process
        summary = build_reference(
            entries, args.out, params, args.pool, args.workers, args.address, cache_dir, show, judge
        )
        print(json.dumps(summary, indent=2), file=result)
    return 0


def _print_written(table, out, **extra) -> None:
    """Print what an expert-set command wrote: where, rows, positives, objects, origins."""
    labels = table.column("label").to_numpy()
    origins = table.column("origin").to_pylist()
    summary = {
        "expert_set": str(Path(out).resolve()),
        "rows": table.num_rows,
        "positives": int(labels.sum()),
        "objects": len(set(table.column("object_id").to_pylist())),
        "rows_by_origin": {o: origins.count(o) for o in sorted(set(origins))},
        **extra,
    }
    print(json.dumps(summary, indent=2))


def _cmd_import(args) -> int:
    from gmd.evaluator.expert_set import read_expert_set, write_expert_set

    table = read_expert_set(args.file)
    write_expert_set(table, args.out)
    with_metrics = int(table.column("sim_success").null_count < table.num_rows)
    _print_written(table, args.out, with_metrics=with_metrics)
    return 0


def _cmd_merge(args) -> int:
    from gmd.evaluator.expert_set import merge_expert_sets, read_expert_set, write_expert_set

    base = read_expert_set(args.base)
    overrides = [read_expert_set(path) for path in args.overrides]
    table = merge_expert_sets(base, *overrides)
    write_expert_set(table, args.out)
    covered = base.num_rows + sum(t.num_rows for t in overrides) - table.num_rows
    _print_written(table, args.out, relabelled=covered)
    return 0


def _cmd_labels(args) -> int:
    from gmd.evaluator.expert_set import write_expert_set
    from gmd.services.pools import export_expert_set, load_pool
    from gmd.services.settings import load_settings
    from gmd.services.store import JobStore

    settings = load_settings()
    pool = load_pool(args.pool, Path(args.data_root or settings.data_root))
    store = JobStore(args.database or settings.database_url)
    store.migrate()
    table = export_expert_set(pool, store.labels(args.pool))
    if not table.num_rows:
        print(f"error: pool {args.pool} has no accepted or rejected candidates", file=sys.stderr)
        return 1
    write_expert_set(table, args.out)
    labels = table.column("label").to_numpy()
    summary = {
        "expert_set": str(Path(args.out).resolve()),
        "rows": table.num_rows,
        "positives": int(labels.sum()),
        "annotators": sorted(set(table.column("annotator").to_pylist())),
    }
    print(json.dumps(summary, indent=2))
    return 0


def _training(args) -> dict:
    from gmd.evaluator.costs import load_group_costs

    return {
        "group_costs": load_group_costs(args.costs),
        "omega": args.omega,
        "target_recall": args.recall,
        "target_precision": args.precision,
    }


def _cmd_train(args) -> int:
    from gmd.evaluator.expert_set import read_expert_set
    from gmd.evaluator.training import train_evaluator

    table = read_expert_set(args.expert_set)
    if table.column("sim_success").null_count == table.num_rows:
        raise ValueError(
            f"{args.expert_set} has no metrics; build it with `gmd expert-set reference` or "
            "compute them first"
        )
    evaluator = train_evaluator(table, seed=args.seed, **_training(args))
    out = evaluator.save(args.out)
    print(json.dumps({"evaluator": str(out.resolve()), **evaluator.report_}, indent=2))
    return 0


def _cmd_report(args) -> int:
    from gmd.evaluator.expert_set import default_reference_path, read_expert_set
    from gmd.evaluator.training import compare_evaluators

    table = read_expert_set(args.expert_set or default_reference_path())
    report = compare_evaluators(
        table,
        test_fraction=args.test_fraction,
        seed=args.seed,
        train_on=args.train_on,
        **_training(args),
    )
    if not args.json:
        paper = report["paper_accuracy_percent"]
        labels = report["labels"]
        origins = ", ".join(f"{n} {o}" for o, n in labels["rows_by_origin"].items())
        print(f"labels: {labels['kind']} ({origins})", file=sys.stderr)
        print(f"the paper's figures are against {report['paper_labels']}", file=sys.stderr)
        print(f"held-out objects: {', '.join(report['test_objects'])}", file=sys.stderr)
        print(f"{'evaluator':20s} {'accuracy':>9s} {'precision':>10s} {'recall':>8s} {'paper':>7s}")
        for name, row in report["evaluators"].items():
            cited = f"{paper[name]:6.1f}%" if name in paper else "      -"
            print(
                f"{name:20s} {100 * row['accuracy']:8.1f}% {100 * row['precision']:9.1f}% "
                f"{100 * row['recall']:7.1f}% {cited}"
            )
        if "scenes" in report["by_domain"]:  # single objects and scenes apart
            for domain, rows in report["by_domain"].items():
                print(f"-- {domain} ({rows['fine']['n']} held-out grasps)")
                for name, row in rows.items():
                    print(
                        f"{name:20s} {100 * row['accuracy']:8.1f}% "
                        f"{100 * row['precision']:9.1f}% {100 * row['recall']:7.1f}%"
                    )
    print(json.dumps(report, indent=2) if args.json else "", end="\n" if args.json else "")
    return 0


def _cmd_show(args) -> int:
    from gmd.evaluator.model import Evaluator
    from gmd.evaluator.registry import evaluator_path

    path = evaluator_path(args.directory)
    evaluator = Evaluator.load(path)
    manifest = json.loads((path / "manifest.json").read_text())
    print(
        json.dumps(
            {
                "path": str(path.resolve()),
                "verified": True,
                **manifest,
                "evaluator_id": evaluator.evaluator_id_,
            },
            indent=2,
        )
    )
    return 0


def _registry(data_root: str | None) -> Path:
    from gmd.services.settings import load_settings

    return Path(data_root or load_settings().data_root).resolve() / "evaluators"


def _cmd_install(args) -> int:
    from gmd.evaluator.model import Evaluator
    from gmd.evaluator.registry import check_installable
    from gmd.schema.files import staged

    check_installable(args.name)
    evaluator = Evaluator.load(args.directory)  # every hash and type checked before copying
    registry = _registry(args.data_root)
    target = registry / args.name
    if target.exists() and not args.replace:
        raise FileExistsError(f"an evaluator named {args.name!r} exists; --replace replaces it")
    # The check above only names the error early: the rename refuses a name taken meanwhile.
    with staged(target, existing="replace" if args.replace else "refuse") as staging:
        shutil.copytree(args.directory, staging, dirs_exist_ok=True)
        Evaluator.load(staging)  # what was copied is what was checked
    print(
        json.dumps(
            {
                "name": args.name,
                "evaluator_id": evaluator.evaluator_id_,
                "content_hash": evaluator.content_hash_,
                "path": str(target),
            },
            indent=2,
        )
    )
    return 0


def _cmd_list(args) -> int:
    from gmd.evaluator.registry import installed_evaluators

    registry = _registry(args.data_root)
    found = installed_evaluators(registry)
    print(json.dumps({"registry": str(registry), "evaluators": found}, indent=2))
    return 0
