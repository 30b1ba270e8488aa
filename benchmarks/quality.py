"""``gmd bench quality``: does hybrid labelling train the better detector (§5, Table 3)?

One plain job annotates a training corpus and an unseen test corpus once, with the dense
recipe (the ranked fill-in at the training operating point, its calibrated ``quality`` and
kept negatives). By default the training objects are generated adversarial and realistic
objects and random_urdfs, at least 200; the test objects are generated ones of other seeds
at the gripper's opening (the hard set) and at realistic sizes, and the household five.
The training images are labelled four ways on the same grasps:

- ``hybrid``: the job's labels (the training operating point), the positives painted with
  their calibrated quality, the negatives explicit;
- ``hybrid_precision``: the same grasps at the evaluator's precision operating point;
- ``epsilon``: Dex-Net 2.0's rule, robust ε-quality (the ``robust_epsilon`` metric) at or
  above a threshold, the best ROC point against the shipped reference set;
- ``sim_success``: Jacquard's rule, the nominal simulated trial succeeded (the job's trial
  where its fine stage ran one, else run here).

Before any training, the independent judge (``gmd.workers.judge``) labels a sample of the
same grasps, stratified by the ways the four policies can label a grasp, and the report
gives the share of each policy's positives it accepts and of its negatives it rejects.
Then the same network, from the same initial weights and batch order, is trained on each
policy's labels (crops around the object, ``NetParams``) and tested on the test objects by
the rectangle metric against every policy's labels, and by executing its ``top_k`` best
distinct grasps at random in-plane poses in two domains: the MuJoCo judge with execution
noise (another engine, other contacts, noise) and PyBullet's nominal trial. Two floors get
the same attempts: the centre of the object's pixels with random axes (``centroid``) and
random pixels of the object with random axes (``random_pixel``). Every result is reported
over all test objects and per size family.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc

from gmd.benchmarks.quality_corpora import experiment_corpus
from gmd.benchmarks.quality_domains import summarise_attempts
from gmd.benchmarks.quality_labels import difficulty_by_group, label_comparison
from gmd.benchmarks.quality_params import QualityParams
from gmd.benchmarks.quality_policies import (
    POLICIES,
    distinct_grasps,
    epsilon_threshold,
    job_costs,
    nominal_successes,
    policy_labellers,
    precision_threshold,
    robust_epsilons,
)
from gmd.benchmarks.quality_report import PAPER_JACCARD, plot_quality, quality_goals
from gmd.benchmarks.quality_training import one_run
from gmd.schema.files import atomic_write_json
from gmd.schema.loader import split_by_object
from gmd.schema.reader import open_dataset
from gmd.services.coordinator import run_job
from gmd.services.raytasks import init_ray
from gmd.workers.generated import GeneratedSpec


def bench_quality(
    params: QualityParams,
    out_dir: str | Path,
    workers: int | None = None,
    cache_dir: str | None = None,
    log: Callable[[str], None] = lambda message: None,
) -> dict[str, Any]:
    """Run the experiment; write ``quality.json`` and ``quality.png`` into ``out_dir``.

    The dataset goes to ``out_dir/dataset`` and is reused by a rerun with the same
    parameters (its committed shards are skipped), so only labelling, training and testing
    repeat; the corpora (generated, and the copies at realistic sizes) are written to
    ``out_dir/corpora``.

    Raises
    ------
    ValueError
        for an object in both corpora, or a generated test corpus whose seed a generated
        training corpus also uses (the kinds of one seed share their shapes).
    """
    check_generated_seeds(params)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    seconds: dict[str, float] = {}
    job = params.job_params()
    train = experiment_corpus(params.train_corpus, out_dir / "corpora")
    test = experiment_corpus(params.test_corpus, out_dir / "corpora") if params.test_corpus else {}
    shared = sorted(set(train) & set(test))
    if shared:
        raise ValueError(f"objects in both the training and the test corpus: {shared[:5]}")
    objects = {**train, **test}
    entries = {object_id: entry for object_id, (entry, _) in objects.items()}
    groups = {object_id: group for object_id, (_, group) in objects.items()}

    log(f"annotating {len(train)} training and {len(test)} test objects")
    mark = time.perf_counter()
    progress = run_job(
        list(entries.values()), out_dir / "dataset", job, workers, cache_dir=cache_dir
    )
    seconds["annotate"] = time.perf_counter() - mark
    dataset = open_dataset(str(out_dir / "dataset"))

    table = dataset.objects()
    ok = set(table.filter(pc.equal(table["status"], "ok")).column("object_id").to_pylist())
    failed = sorted(set(entries) - ok)
    train_ok = [o for o in train if o in ok]
    test_ok = [o for o in test if o in ok]

    log("robust epsilon and the nominal trial of every grasp")
    mark = time.perf_counter()
    threshold = epsilon_threshold()
    epsilons = robust_epsilons(dataset, entries, job)
    seconds["robust_epsilon"] = time.perf_counter() - mark
    mark = time.perf_counter()
    successes = nominal_successes(dataset, entries, job)
    seconds["nominal_trials"] = time.perf_counter() - mark
    precision = precision_threshold()
    labellers = policy_labellers(epsilons, threshold["threshold"], successes, precision)

    log("the judge labels a stratified sample of the grasps")
    mark = time.perf_counter()
    init_ray(workers, None)
    grasps = distinct_grasps(dataset, labellers)
    label_level = label_comparison(grasps, groups, entries, params, cache_dir)
    seconds["judge_labels"] = time.perf_counter() - mark

    runs = []
    for seed in params.seeds:
        log(f"seed {seed}")
        if test:
            split = {"train": train_ok, "test": test_ok}
        else:
            split = split_by_object(
                train_ok, {"train": 1 - params.test_share, "test": params.test_share}, seed
            )
        runs.append(
            one_run(params, seed, split, dataset, entries, groups, labellers, cache_dir, log)
        )
    seconds["train"] = sum(t["seconds"] for r in runs for t in r["training"].values())
    seconds["simulate"] = sum(r["seconds_simulate"] for r in runs)
    seconds["total"] = time.perf_counter() - started
    attempts = [a for r in runs for a in r["attempts"]]
    images = sum(r["test_images"] for r in runs)
    jaccard = {
        model: {
            labels: sum(r["jaccard"][model][labels] * r["test_images"] for r in runs) / images
            for labels in POLICIES
        }
        for model in params.trained
    }
    simulated = summarise_attempts(attempts)
    report = {
        "benchmark": "quality",
        "params": dataclasses.asdict(params),
        "dataset": str((out_dir / "dataset").resolve()),
        "job": {
            "objects": progress.done,
            "failed": failed,
            "train_objects": len(train_ok),
            "test_objects": len(test_ok),
            "grasps": progress.grasps,
            "images": progress.images,
        },
        "epsilon_threshold": threshold,
        "precision_threshold": precision,
        "annotation": job_costs(dataset),
        "label_level": label_level,
        "difficulty": difficulty_by_group(grasps, groups, label_level),
        # Over every seed: attempts pooled, Jaccard weighted by each run's test images.
        "test_images": images,
        "trained": list(params.trained),
        "training": {
            p: {
                "positive_share": float(np.mean([r["training"][p]["positive_share"] for r in runs]))
            }
            for p in params.trained
        },
        "jaccard": jaccard,
        "simulated": simulated,
        "goals": quality_goals(simulated, jaccard),
        "goals_on_precision": quality_goals(simulated, jaccard, "precision"),
        "runs": runs,
        "paper": {"jaccard_gr_convnet": PAPER_JACCARD},
        "seconds": seconds,
    }
    atomic_write_json(out_dir / "quality.json", report)
    plot_quality(report, out_dir / "quality.png")
    return report


def check_generated_seeds(params: QualityParams) -> None:
    # Both generated kinds of one seed are the same shapes (the realistic kind rescales the
    # adversarial one), so a test seed that training uses would test seen shapes.
    def seeds(spec: str | None) -> set[int]:
        parsed = (GeneratedSpec.parse(part) for part in (spec or "").split("+") if part)
        return {p.seed for p in parsed if p is not None}

    if params.test_corpus is None:
        return
    shared = seeds(params.train_corpus) & seeds(params.test_corpus)
    if shared:
        raise ValueError(
            f"generated test objects must not share a seed with training ones (seeds "
            f"{sorted(shared)}): both kinds of one seed are the same shapes"
        )
