"""``gmd bench quality``: does hybrid labelling give better training data (§5, Table 3)?

One job annotates a training corpus and an unseen test corpus once, with the metrics every
policy needs computed for every grasp (by default generated adversarial objects with
disjoint seeds, and the household objects among the test ones). The training images are
labelled four ways from the same grasps:

- ``hybrid``: the factory's evaluator (coarse tree, then XGBoost and SVM) under the full
  protocol (every coarse positive filled in, all five noisy trials), the ``label`` column;
- ``hybrid_job``: the same evaluator as a plain job runs it by default (noisy trials
  stopped once they cannot change the label, the per-object fill-in budget): a second job
  over the same objects and candidates, its positives;
- ``epsilon``: Dex-Net 2.0's rule, robust ε-quality (the ``robust_epsilon`` metric) at or
  above a threshold, the best ROC point against the shipped reference set (the rule of the
  evaluator comparison, ``gmd evaluator report``);
- ``sim_success``: Jacquard's rule, the nominal simulated trial succeeded.

Before any training, the independent judge (``gmd.workers.judge``) labels a sample of the
same grasps, stratified by the ways the four policies can label a grasp, and the
report gives the share of each policy's positives it accepts and of its negatives it
rejects. Then the same network, from the same initial weights and batch order, is trained
on the labels of each policy of ``QualityParams.trained`` and tested on the test objects
by the rectangle metric against every policy's labels and by executing its top grasp at
random in-plane poses in two domains: the MuJoCo judge with execution noise (another
engine, other contacts, noise) and PyBullet's nominal trial. Two floors get the same
attempts: the centre of the object's pixels with a random axis (``centroid``) and a random
pixel of the object with a random axis (``random_pixel``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pybullet_data
from scipy.stats import binomtest, norm

from gmd.evaluator.expert_set import default_reference_path
from gmd.evaluator.training import best_roc_threshold
from gmd.schema.evaluation import jaccard_accuracy
from gmd.schema.export import object_mask
from gmd.schema.files import atomic_write_json
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.loader import GraspImageDataset, grasp_targets, split_by_object
from gmd.schema.reader import open_dataset
from gmd.services.coordinator import run_job
from gmd.services.raytasks import init_ray
from gmd.workers.corpus import (
    NAMED_CORPORA,
    CorpusEntry,
    discover_corpus,
    locate_corpus,
    open_corpus,
    random_objects,
)
from gmd.workers.generated import GeneratedSpec, generated_recipes
from gmd.workers.grasp_execution import GraspTester, GraspView, InPlanePose
from gmd.workers.job import JOB_DEFAULTS
from gmd.workers.judge import JudgeObject, JudgeParams
from gmd.workers.judge_attempts import AttemptNoise, Judge
from gmd.workers.objects import grasps_metrics, object_rng
from gmd.workers.params import JobParams
from gmd.workers.preparation import PrepareParams, default_cache_root
from gmd.workers.rendering import CameraParams

# Every label policy: the label-level comparison covers them all.
POLICIES = ("hybrid", "hybrid_job", "epsilon", "sim_success")
# The networks trained by default: the paper's three policies (Table 3).
PAPER_POLICIES = ("hybrid", "epsilon", "sim_success")
FLOORS = ("centroid", "random_pixel")
# A policy's letter in the name of a label cell ("hj--": positive for hybrid and hybrid_job).
CELL_LETTERS = {"hybrid": "h", "hybrid_job": "j", "epsilon": "e", "sim_success": "s"}
# The independent domain first: it is the one the goals are judged in.
DOMAINS = ("judge", "pybullet")
PAPER_JACCARD = 0.742  # GR-ConvNet trained and tested on the paper's own data


@dataclass(frozen=True)
class NetParams:
    """Network size and training schedule.

    Attributes
    ----------
    channels : width of the stem; the two stride-2 stages double it twice
    residual_blocks : blocks at a quarter of the image resolution (GR-ConvNet has 5)
    epochs, batch_size, learning_rate : Adam, GR-ConvNet's optimiser, at a fixed rate
    width_scale : pixels that map to a width target of 1 (GR-ConvNet divides by 150 px on
        300 px images; we divide by half the image side)
    depth_clip : metres; depth is centred on the image's median and clipped to ± this,
        then divided by it, so the input is in [-1, 1]
    seed : the weights' initialisation and the batch order
    """

    channels: int = 16
    residual_blocks: int = 3
    epochs: int = 30
    batch_size: int = 8
    learning_rate: float = 1e-3
    width_scale: float = 80.0
    depth_clip: float = 0.1
    seed: int = 0


def _experiment_preparation() -> PrepareParams:
    # The generated objects keep their size (longest side 10 cm, the gripper's opening) and
    # only footprints wider than the whole opening shrink: the default fit (80 % of it)
    # would shrink a 10 cm ring until it can be grasped across, undoing the "wide" recipe.
    return PrepareParams(target_size=0.10, fit_fraction=1.0)


@dataclass(frozen=True)
class QualityParams:
    """What the experiment annotates, trains and tests; ``quick()`` is the CI size.

    Attributes
    ----------
    train_corpus, test_corpus : corpus specs (``experiment_corpus``), joined by ``+``. With
        ``test_corpus`` None the training corpus is split by object instead, ``test_share``
        of it held out, another split per seed
    prepare : how every object is prepared (see ``_experiment_preparation``)
    grid_step, n_angles : candidate density (1.5 cm: a thin-walled cup costs 330 CPU-s at
        1 cm, every grasp with its trial); n_views, image_size, fov_deg : the images.
        A 30° field of view makes the 10 cm objects about a third of a 160 px image.
    poses : attempts per test object and seed, each at a random in-plane pose, in each
        domain
    max_offset : metres, the largest shift of a pose (the yaw is uniform)
    net : network and training schedule
    seeds : one run per seed, each with its own initial weights, batch order and test poses
        (and its own split when the test corpus is the training corpus); the report pools
        them
    job_seed : the annotation job's seed; apart from ``seeds`` so that other training
        seeds reuse the annotated dataset
    label_sample : grasps the judge labels per cell of the ways the policies can label a
        grasp (fewer where a cell has fewer), for the label-level comparison
    judge : the independent judge: its noise, its attempts per labelled grasp and its
        threshold for the label-level comparison; one attempt per test attempt
    trained : the policies a network is trained on (every policy is compared at the
        label level regardless); the paper's three by default
    fill_in_budget : the ``hybrid_job`` labels' per-object fill-in budget (a plain job's
        default)
    """

    train_corpus: str = "adversarial:24:1"
    test_corpus: str | None = "adversarial:15:2+household"
    test_share: float = 0.25
    prepare: PrepareParams = field(default_factory=_experiment_preparation)
    grid_step: float = 0.015
    n_angles: int = 10
    n_views: int = 8
    image_size: int = 160
    fov_deg: float = 30.0
    poses: int = 5
    max_offset: float = 0.03
    net: NetParams = field(default_factory=NetParams)
    seeds: tuple[int, ...] = (0, 1, 2)
    job_seed: int = 0
    label_sample: int = 40
    judge: JudgeParams = field(default_factory=JudgeParams)
    trained: tuple[str, ...] = PAPER_POLICIES
    fill_in_budget: int = JOB_DEFAULTS.fill_in_budget

    def __post_init__(self) -> None:
        unknown = [p for p in self.trained if p not in POLICIES]
        if unknown or not self.trained or len(set(self.trained)) < len(self.trained):
            raise ValueError(
                f"trained policies must be distinct names of {', '.join(POLICIES)}; "
                f"got {', '.join(self.trained) or 'none'}"
            )
        if self.fill_in_budget < 0:
            raise ValueError("fill_in_budget is a count of grasps (0 for no budget)")
        # In POLICIES' order, so that a pair of models is always named the same way.
        object.__setattr__(self, "trained", tuple(p for p in POLICIES if p in self.trained))

    @classmethod
    def quick(cls, **changes: Any) -> QualityParams:
        """Five generated objects, coarse grids, small images, two epochs, a judge of four
        attempts and a network for every policy: every step of the full run in a few
        minutes on two cores."""
        quick = cls(
            train_corpus="adversarial:3:11",
            test_corpus="adversarial:2:12",
            grid_step=0.02,
            n_angles=6,
            n_views=3,
            image_size=96,
            poses=2,
            net=NetParams(epochs=2, width_scale=48.0),
            seeds=(0,),
            label_sample=2,
            judge=JudgeParams(attempts=4),
            trained=POLICIES,
        )
        return dataclasses.replace(quick, **changes)

    def job_params(self) -> JobParams:
        """The annotation job: every grasp gets the groups the two single-metric policies
        need (the hybrid labels are the lazy evaluator's, unchanged by them), and the
        evaluator's fill-in runs the full protocol (every coarse positive, all noisy
        trials): the reference the cheaper ``hybrid_job`` labels are measured against."""
        return JobParams.of(
            grid_step=self.grid_step,
            angles=self.n_angles,
            views=self.n_views,
            image_size=self.image_size,
            target_size=self.prepare.target_size,
            seed=self.job_seed,
            shard_size=1,
            metrics="robust_priori,trial",
            prepare=self.prepare,
            camera=CameraParams(fov_deg=self.fov_deg),
            sequential_trials=False,
        )

    def factory_job_params(self) -> JobParams:
        """The ``hybrid_job`` labels' job: the same objects, candidates and images as
        ``job_params``, labelled as a plain job labels them by default (only what the
        evaluator asks for, noisy trials stopped once they cannot change the label, at most
        ``fill_in_budget`` grasps filled in per object)."""
        return dataclasses.replace(
            self.job_params().with_options(metrics=None, fill_in_budget=self.fill_in_budget),
            sequential_trials=True,
        )


def experiment_corpus(spec: str, corpora_dir: str | Path) -> dict[str, tuple[CorpusEntry, str]]:
    """The objects a corpus spec names, each with its group (the recipe of a generated
    object, else the corpus it came from).

    A spec is one or more parts joined by ``+``: a generated kind (``adversarial:COUNT:SEED``,
    written under ``corpora_dir`` unless already there), ``random_urdfs:FIRST:COUNT``, a
    named corpus (``demo``, ``reference``, ``household``), or a directory or manifest.
    Objects of generated corpora and directories are named ``<corpus>/<file>``, so two
    corpora of the same kind cannot give two objects one name.

    Returns
    -------
    objects : object_id to (entry, group), in the spec's order

    Raises
    ------
    ValueError
        for a malformed part or an object named twice; CorpusError for a missing path.
    """
    objects: dict[str, tuple[CorpusEntry, str]] = {}

    def add(entry: CorpusEntry, group: str) -> None:
        if entry.object_id in objects:
            raise ValueError(f"{spec!r} names object {entry.object_id} twice")
        objects[entry.object_id] = (entry, group)

    for part in spec.split("+"):
        generated = GeneratedSpec.parse(part)
        if generated is not None:
            directory = generated.write(corpora_dir)
            recipes = generated_recipes(directory)
            for entry in discover_corpus(directory):
                add(
                    dataclasses.replace(entry, object_id=f"{generated.name}/{entry.object_id}"),
                    recipes.get(entry.object_id, generated.kind),
                )
        elif part.startswith("random_urdfs:"):
            try:
                first, count = (int(n) for n in part.split(":")[1:])
            except ValueError:
                raise ValueError(
                    f"random_urdfs takes random_urdfs:FIRST:COUNT, not {part!r}"
                ) from None
            for entry in random_objects(first, count):
                add(entry, "random_urdfs")
        elif part in NAMED_CORPORA:
            for entry in open_corpus(part):
                add(entry, part)
        else:
            located = Path(locate_corpus(part))
            name = located.name if located.is_dir() else located.stem
            recipes = generated_recipes(located) if located.is_dir() else {}
            for entry in open_corpus(part):
                add(
                    dataclasses.replace(entry, object_id=f"{name}/{entry.object_id}"),
                    recipes.get(entry.object_id, name),
                )
    return objects


def epsilon_threshold() -> dict[str, Any]:
    """Robust ε's best ROC point (Youden's J) against the shipped reference set's labels.

    The reference set holds every metric of its grasps, robust ε among them; it is computed
    here (as for the job's grasps, with the default job parameters the set was built with)
    only for rows where it is missing.
    """
    table = pq.read_table(default_reference_path())
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    sources = table.column("source").to_pylist()
    poses = np.column_stack([table.column(k).to_numpy() for k in ("x", "y", "z", "phi")])
    values = table.column("robust_epsilon").to_numpy(zero_copy_only=False).astype(np.float64)
    for object_id in dict.fromkeys(objects[np.isnan(values)]):
        rows = np.flatnonzero(objects == object_id)
        entry = _reference_entry(object_id, sources[rows[0]])
        store = grasps_metrics(entry, JobParams(), poses[rows, :3], poses[rows, 3])
        values[rows] = store.metric("robust_epsilon")
    labels = table.column("label").to_numpy()
    threshold = best_roc_threshold(labels, values)
    chosen = values >= threshold
    return {
        "threshold": threshold,
        "reference_grasps": len(labels),
        "true_positive_rate": float(chosen[labels == 1].mean()),
        "false_positive_rate": float(chosen[labels == 0].mean()),
    }


def _reference_entry(object_id: str, source: str) -> CorpusEntry:
    # The set records where its meshes were on the machine that built it: find the same
    # file in this machine's pybullet_data.

    local = Path(pybullet_data.getDataPath()) / object_id
    return CorpusEntry(object_id, str(local if local.exists() else source))


def robust_epsilons(
    dataset, entries: dict[str, CorpusEntry], params: JobParams
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Robust ε of every annotated grasp of the dataset.

    Returns
    -------
    epsilons : object_id to (candidate ids, sorted, (k,) int64; their robust ε, (k,) float64)
    """
    table = dataset.grasps().select(["object_id", "candidate_id", "x", "y", "z", "phi"])
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    candidates = table.column("candidate_id").to_numpy()
    poses = np.column_stack([table.column(k).to_numpy() for k in ("x", "y", "z", "phi")])
    epsilons = {}
    for object_id in dict.fromkeys(objects):
        rows = np.flatnonzero(objects == object_id)
        ids, first = np.unique(candidates[rows], return_index=True)
        chosen = rows[first]
        store = grasps_metrics(entries[object_id], params, poses[chosen, :3], poses[chosen, 3])
        epsilons[object_id] = (ids, store.metric("robust_epsilon"))
    return epsilons


def job_positives(dataset, job_dataset) -> dict[str, np.ndarray]:
    """Per object, the sorted candidate ids the factory-default job labels positive.

    Raises
    ------
    RuntimeError
        when a grasp the second job kept is not the annotation job's grasp of the same
        candidate id (another pose): the two jobs must sample the same candidates.
    """
    columns = ["object_id", "candidate_id", "x", "y", "z", "phi", "label"]
    full = dataset.grasps().select(columns[:-1])
    pose_of = {
        (o, c): p
        for o, c, *p in zip(*(full.column(k).to_pylist() for k in columns[:-1]), strict=True)
    }
    kept = job_dataset.grasps().select(columns)
    positives: dict[str, list[int]] = {}
    for o, c, *pose, label in zip(*(kept.column(k).to_pylist() for k in columns), strict=True):
        known = pose_of.get((o, c))
        if known is None or not np.allclose(known, pose, atol=1e-9):
            raise RuntimeError(
                f"the factory-default job's grasp {c} of {o} is not the annotation job's "
                f"({known} against {pose}): the two jobs sampled other candidates"
            )
        if label == 1:
            positives.setdefault(o, []).append(c)
    return {o: np.unique(np.asarray(ids, np.int64)) for o, ids in positives.items()}


def job_costs(dataset) -> dict[str, Any]:
    """A job's physics and CPU, summed over its annotated objects."""
    table = dataset.objects()
    table = table.filter(pc.equal(table["status"], "ok"))

    def total(column: str) -> float:
        return float(pc.sum(table[column]).as_py() or 0)

    return {
        "objects": table.num_rows,
        "trials": int(total("n_trials")),
        "cpu_seconds": total("cpu_seconds"),
        "filled_in": int(total("n_filled_in")),
        "unlabelled": int(total("n_unlabelled")),
        "positives": int(total("n_positive")),
    }


def label_overlap(labels: dict[str, np.ndarray]) -> dict[str, int]:
    """How the factory-default job's positives sit among the full protocol's, grasp by grasp."""
    full, job = labels["hybrid"] == 1, labels["hybrid_job"] == 1
    return {
        "both": int((full & job).sum()),
        "full_only": int((full & ~job).sum()),
        "job_only": int((job & ~full).sum()),
        "grasps": len(full),
    }


def policy_labellers(
    epsilons: dict[str, tuple[np.ndarray, np.ndarray]],
    threshold: float,
    job_positive_ids: dict[str, np.ndarray],
) -> dict[str, Callable[[pa.Table], np.ndarray]]:
    """Each policy as a ``GraspImageDataset`` labeller of one image's grasp rows."""

    def hybrid(rows: pa.Table) -> np.ndarray:
        return rows.column("label").to_numpy()

    def hybrid_job(rows: pa.Table) -> np.ndarray:
        objects = np.asarray(rows.column("object_id").to_pylist(), object)
        candidates = rows.column("candidate_id").to_numpy()
        labels = np.zeros(len(rows), np.int8)
        for object_id in set(objects):
            mine = objects == object_id
            positive = job_positive_ids.get(object_id, np.zeros(0, np.int64))
            labels[mine] = np.isin(candidates[mine], positive)
        return labels

    def epsilon(rows: pa.Table) -> np.ndarray:
        objects = np.asarray(rows.column("object_id").to_pylist(), object)
        candidates = rows.column("candidate_id").to_numpy()
        labels = np.zeros(len(rows), np.int8)
        for object_id in set(objects):  # one object per image
            mine = objects == object_id
            ids, values = epsilons[object_id]
            labels[mine] = values[np.searchsorted(ids, candidates[mine])] >= threshold
        return labels

    def sim_success(rows: pa.Table) -> np.ndarray:
        success = rows.column("sim_success").to_numpy(zero_copy_only=False)
        return (np.nan_to_num(success.astype(np.float64)) == 1).astype(np.int8)

    return {
        "hybrid": hybrid,
        "hybrid_job": hybrid_job,
        "epsilon": epsilon,
        "sim_success": sim_success,
    }


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (scipy's ``binomtest``)."""
    if n == 0:
        return (0.0, 1.0)
    interval = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return (float(interval.low), float(interval.high))


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test of paired outcomes (ties dropped): the chance of a split at
    least this uneven if both were equally good."""
    if wins + losses == 0:
        return 1.0
    return float(binomtest(wins, wins + losses, 0.5).pvalue)


def bench_quality(
    params: QualityParams,
    out_dir: str | Path,
    workers: int | None = None,
    cache_dir: str | None = None,
    log: Callable[[str], None] = lambda message: None,
) -> dict[str, Any]:
    """Run the experiment; write ``quality.json`` and ``quality.png`` into ``out_dir``.

    The dataset goes to ``out_dir/dataset`` and the ``hybrid_job`` labels' to
    ``out_dir/dataset-job``; both are reused by a rerun with the same parameters (their
    committed shards are skipped), so only training and testing repeat; generated corpora
    are written to ``out_dir/corpora``.
    """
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

    log("the same objects as a plain job labels them by default")
    mark = time.perf_counter()
    run_job(
        list(entries.values()),
        out_dir / "dataset-job",
        params.factory_job_params(),
        workers,
        cache_dir=cache_dir,
    )
    seconds["annotate_job"] = time.perf_counter() - mark
    job_dataset = open_dataset(str(out_dir / "dataset-job"))
    table = dataset.objects()
    ok = set(table.filter(pc.equal(table["status"], "ok")).column("object_id").to_pylist())
    failed = sorted(set(entries) - ok)
    train_ok = [o for o in train if o in ok]
    test_ok = [o for o in test if o in ok]

    log("robust epsilon of every grasp")
    mark = time.perf_counter()
    threshold = epsilon_threshold()
    epsilons = robust_epsilons(dataset, entries, job)
    seconds["robust_epsilon"] = time.perf_counter() - mark
    labellers = policy_labellers(
        epsilons, threshold["threshold"], job_positives(dataset, job_dataset)
    )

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
            _one_run(params, seed, split, dataset, entries, groups, labellers, cache_dir, log)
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
        "jobs": {"full": job_costs(dataset), "factory": job_costs(job_dataset)},
        "hybrid_against_job": label_overlap(grasps["labels"]),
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
        "runs": runs,
        "paper": {"jaccard_gr_convnet": PAPER_JACCARD},
        "seconds": seconds,
    }
    atomic_write_json(out_dir / "quality.json", report)
    plot_quality(report, out_dir / "quality.png")
    return report


def distinct_grasps(
    dataset, labellers: dict[str, Callable[[pa.Table], np.ndarray]]
) -> dict[str, Any]:
    """Every distinct annotated grasp once, with its pose and each policy's label.

    Returns
    -------
    grasps : ``object_id`` (n,) object, ``candidate_id`` (n,) int64, ``pose`` (n, 4) float64
        (x, y, z, phi in the object's prepared pose), ``labels`` policy to (n,) int8
    """
    table = dataset.grasps().select(
        ["object_id", "candidate_id", "x", "y", "z", "phi", "label", "sim_success"]
    )
    objects = np.asarray(table.column("object_id").to_pylist(), object)
    candidates = table.column("candidate_id").to_numpy()
    keys = np.char.add(objects.astype(str), np.char.add("#", candidates.astype(str)))
    _, first = np.unique(keys, return_index=True)
    first = np.sort(first)
    rows = table.take(pa.array(first))
    labels = {name: labeller(rows) for name, labeller in labellers.items()}
    return {
        "object_id": objects[first],
        "candidate_id": candidates[first],
        "pose": np.column_stack([rows.column(k).to_numpy() for k in ("x", "y", "z", "phi")]),
        "labels": {name: np.asarray(v, np.int8) for name, v in labels.items()},
    }


def _judge_for(entry: CorpusEntry, job: JobParams, params: JudgeParams, cache_dir) -> tuple:
    tester = GraspTester(entry, job, Path(cache_dir) if cache_dir else None)
    prepared = tester.prepared
    judge = Judge(
        JudgeObject.from_mesh(prepared.mesh, prepared.mass, prepared.com),
        job.gripper,
        params,
        Path(cache_dir) if cache_dir else default_cache_root(),
    )
    return tester, judge


def judge_sampled_grasps(
    entry: CorpusEntry,
    job: JobParams,
    params: JudgeParams,
    cache_dir: str | None,
    grasps: np.ndarray,
    seed: int,
) -> np.ndarray:
    """(k,) float64: the judge's success rate of each of one object's (k, 4) grasps."""
    _, judge = _judge_for(entry, job, params, cache_dir)
    rng = object_rng(seed, f"quality-labels:{entry.object_id}")
    return np.array([judge.success_rate(grasp, rng)[0] for grasp in grasps])


def label_cells(labels: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) int: which of the 2^k ways the k policies label each grasp (bit k = policy k)."""
    return sum(labels[name].astype(np.int64) << k for k, name in enumerate(POLICIES))


def stratified_share(
    cells: np.ndarray, sampled: np.ndarray, values: np.ndarray, include
) -> dict[str, Any]:
    """The share of a population of grasps with a property, from a sample stratified by cell.

    Parameters
    ----------
    cells : (n,) int, every grasp's cell; sampled : (k,) int, indices of the judged grasps
    values : (k,) 0/1, the property of each judged grasp
    include : the cells the population is made of

    Returns
    -------
    share : ``estimate`` (each cell's sample share weighted by its size), its normal
        ``interval_95`` (the stratified variance with the finite-population correction,
        clipped to [0, 1]; a cell's variance uses its share as (x + 1) / (n + 2), so that a
        cell whose few judged grasps all agree is not taken as certain, unless all of it
        was judged), ``grasps`` in the population and ``judged`` of them
    """
    include = [c for c in include if (cells == c).any()]
    sizes = np.array([(cells == c).sum() for c in include], np.float64)
    total = sizes.sum()
    if total == 0:
        return {"estimate": None, "interval_95": None, "grasps": 0, "judged": 0}
    estimate = variance = 0.0
    judged = 0
    for c, size in zip(include, sizes, strict=True):
        chosen = values[cells[sampled] == c].astype(np.float64)
        n = len(chosen)
        judged += n
        mean = chosen.mean()
        estimate += size / total * mean
        smoothed = (chosen.sum() + 1) / (n + 2)
        variance += (size / total) ** 2 * smoothed * (1 - smoothed) / n * (1 - n / size)
    half = float(norm.ppf(0.975) * np.sqrt(variance))
    return {
        "estimate": float(estimate),
        "interval_95": [max(0.0, estimate - half), min(1.0, estimate + half)],
        "grasps": int(total),
        "judged": judged,
    }


def label_comparison(
    grasps: dict[str, Any],
    groups: dict[str, str],
    entries: dict[str, CorpusEntry],
    params: QualityParams,
    cache_dir: str | None,
) -> dict[str, Any]:
    """Each policy's labels against the judge's on the same grasps, before any training.

    ``params.label_sample`` grasps of each non-empty cell (how the policies label a grasp)
    are drawn at random and judged (``params.judge.attempts`` noisy attempts,
    accepted at its ``success_threshold``), one Ray task per object. For every policy the
    report estimates, over all annotated grasps, the share of its positives the judge
    accepts, the share of its negatives the judge rejects, and its agreement with the judge.

    Returns
    -------
    comparison : ``policies`` (per policy the three shares, each from ``stratified_share``),
        ``cells`` (per cell: grasps, judged, accepted), ``sampled`` (indices into ``grasps``)
        and ``accepted`` (0/1 per sampled grasp), ``attempts`` in all
    """
    import ray

    cells = label_cells(grasps["labels"])
    rng = np.random.default_rng([params.job_seed, 18])
    sampled = np.sort(
        np.concatenate(
            [
                rng.choice(members, min(len(members), params.label_sample), replace=False)
                for c in range(2 ** len(POLICIES))
                if len(members := np.flatnonzero(cells == c))
            ]
            or [np.zeros(0, np.int64)]
        )
    ).astype(np.int64)
    task = ray.remote(num_cpus=1)(judge_sampled_grasps)
    job = params.job_params()
    by_object = {}
    for object_id in dict.fromkeys(grasps["object_id"][sampled]):
        mine = sampled[grasps["object_id"][sampled] == object_id]
        by_object[object_id] = (
            mine,
            task.remote(
                entries[object_id],
                job,
                params.judge,
                cache_dir,
                grasps["pose"][mine],
                params.job_seed,
            ),
        )
    rates = np.zeros(len(sampled))
    position = {index: k for k, index in enumerate(sampled)}
    for mine, ref in by_object.values():
        rates[[position[i] for i in mine]] = ray.get(ref)
    accepted = (rates >= params.judge.success_threshold).astype(np.int8)
    every = range(2 ** len(POLICIES))
    policies = {}
    for k, name in enumerate(POLICIES):
        positive = [c for c in every if c >> k & 1]
        negative = [c for c in every if not c >> k & 1]
        said = (cells[sampled] >> k & 1).astype(np.int8)
        policies[name] = {
            "judge_accepts_positives": stratified_share(cells, sampled, accepted, positive),
            "judge_rejects_negatives": stratified_share(cells, sampled, 1 - accepted, negative),
            "agreement": stratified_share(cells, sampled, (accepted == said).astype(int), every),
        }
    return {
        "policies": policies,
        "judge_positive_share": stratified_share(cells, sampled, accepted, every),
        "cells": {
            "".join(CELL_LETTERS[p] if c >> k & 1 else "-" for k, p in enumerate(POLICIES)): {
                "grasps": int((cells == c).sum()),
                "judged": int((cells[sampled] == c).sum()),
                "accepted": int(accepted[cells[sampled] == c].sum()),
            }
            for c in every
        },
        "sampled": sampled.tolist(),
        "accepted": accepted.tolist(),
        "attempts": int(len(sampled) * params.judge.attempts),
    }


def difficulty_by_group(
    grasps: dict[str, Any], groups: dict[str, str], label_level: dict[str, Any]
) -> dict[str, Any]:
    """Per group (a generated recipe, or the corpus): objects, distinct grasps, each
    policy's share of positives, and the judge's share of positives estimated from the
    stratified sample (each judged grasp weighted by its cell's size over its sample's)."""
    cells = label_cells(grasps["labels"])
    sampled = np.asarray(label_level["sampled"], np.int64)
    accepted = np.asarray(label_level["accepted"], np.float64)
    weight = np.zeros(len(sampled))
    for c in np.unique(cells[sampled]):
        mine = cells[sampled] == c
        weight[mine] = (cells == c).sum() / mine.sum()
    member = np.array([groups.get(o, "?") for o in grasps["object_id"]], object)
    out = {}
    for group in dict.fromkeys(groups.values()):
        rows = member == group
        if not rows.any():
            continue
        judged = member[sampled] == group
        out[group] = {
            "objects": int(len(set(grasps["object_id"][rows]))),
            "grasps": int(rows.sum()),
            **{f"{p}_positive_share": float(grasps["labels"][p][rows].mean()) for p in POLICIES},
            "judge_positive_share": float((weight * accepted)[judged].sum() / rows.sum()),
            "judged": int(judged.sum()),
        }
    return out


def _one_run(
    params: QualityParams,
    seed: int,
    split: dict[str, list[str]],
    dataset,
    entries: dict[str, CorpusEntry],
    groups: dict[str, str],
    labellers: dict[str, Callable[[pa.Table], np.ndarray]],
    cache_dir: str | None,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """One run: a network trained on each of ``params.trained``'s labels of the split's
    training objects, both tests run on its test objects."""
    from gmd.services.bench.grasp_net import (
        network_input,
        predict_maps,
        target_array,
        top_grasp,
        train_network,
    )

    if not split["train"] or not split["test"]:
        raise RuntimeError(
            f"{len(split['train'])} training and {len(split['test'])} test objects annotated: "
            "the experiment needs both"
        )
    net_params = dataclasses.replace(params.net, seed=seed)
    images = {name: GraspImageDataset(dataset, split[name]) for name in ("train", "test")}
    inputs = {
        name: np.stack(
            [network_input(images[name][i]["depth"], net_params) for i in range(len(images[name]))]
        )
        for name in images
    }
    shape = (params.image_size, params.image_size)
    labelled = {
        name: {policy: _relabelled(dataset, split[name], labellers[policy]) for policy in POLICIES}
        for name in images
    }
    # The jaw is every grasp's, whatever its label: any policy's rows give it.
    jaw_px = float(np.median(np.concatenate([g.jaw for g in labelled["train"]["hybrid"]])))

    models, training = {}, {}
    for policy in params.trained:
        grasps = labelled["train"][policy]
        targets = np.stack([target_array(grasp_targets(g, shape), net_params) for g in grasps])
        log(f"training on {policy} labels: {len(targets)} images, {net_params.epochs} epochs")
        mark = time.perf_counter()
        models[policy], losses = train_network(inputs["train"], targets, net_params)
        positives = np.concatenate([g.labels for g in grasps])
        training[policy] = {
            "seconds": time.perf_counter() - mark,
            "loss_first_epoch": losses[0],
            "loss_last_epoch": losses[-1],
            "positive_share": float(positives.mean()) if len(positives) else 0.0,
            "images_with_positives": int(sum(bool(g.labels.any()) for g in grasps)),
        }

    log("rectangle metric on the unseen objects")
    predicted_maps = {p: predict_maps(models[p], inputs["test"]) for p in params.trained}
    predictions = {
        p: [top_grasp(m, net_params, jaw_px) for m in predicted_maps[p]] for p in params.trained
    }
    jaccard = {
        model: {
            labels: jaccard_accuracy(predictions[model], labelled["test"][labels])
            for labels in POLICIES
        }
        for model in params.trained
    }

    log(f"simulated grasps: {len(split['test'])} objects x {params.poses} poses x 2 domains")
    mark = time.perf_counter()
    attempts = simulated_attempts(params, seed, split["test"], entries, models, jaw_px, cache_dir)
    for attempt in attempts:
        attempt["group"] = groups.get(attempt["object_id"], "?")
    return {
        "seed": seed,
        "train_objects": split["train"],
        "test_objects": split["test"],
        "training": training,
        "jaccard": jaccard,
        "test_images": len(images["test"]),
        "test_images_with_positives": {
            p: int(sum(bool(g.labels.any()) for g in labelled["test"][p])) for p in POLICIES
        },
        "simulated": summarise_attempts(attempts),
        "attempts": attempts,
        "seconds_simulate": time.perf_counter() - mark,
    }


def _relabelled(dataset, objects: list[str], labeller) -> list[PlanarGrasps]:
    images = GraspImageDataset(dataset, objects, labeller=labeller)
    return [images[i]["grasps"] for i in range(len(images))]


def floor_grasp(
    view: GraspView, rng: np.random.Generator, max_opening: float, kind: str
) -> dict[str, float]:
    """A floor's grasp in ``view``: the centre of the object's pixels (``centroid``) or a
    pixel of the object drawn uniformly (``random_pixel``), a uniformly random axis, opened
    fully. An image that shows none of the object gets the image centre."""
    mask = object_mask(view.depth, view.intrinsics, view.extrinsics)
    h, w = view.depth.shape
    pixels = np.argwhere(mask)
    if not len(pixels):
        v, u = (h - 1) / 2, (w - 1) / 2
    elif kind == "centroid":
        v, u = pixels.mean(axis=0)
    elif kind == "random_pixel":
        v, u = pixels[rng.integers(len(pixels))]
    else:
        raise ValueError(f"unknown floor {kind!r}; known: {', '.join(FLOORS)}")
    seen = view.depth[mask] if mask.any() else view.depth[view.depth > 0]
    width_px = max_opening * view.intrinsics[0, 0] / float(np.median(seen))
    return {
        "u": float(u),
        "v": float(v),
        "angle": rng.uniform(-np.pi / 2, np.pi / 2),
        "width_px": width_px,
    }


def simulated_attempts(
    params: QualityParams,
    seed: int,
    test_objects: list[str],
    entries: dict[str, CorpusEntry],
    models: dict[str, Any],
    jaw_px: float,
    cache_dir: str | None = None,
) -> list[dict[str, Any]]:
    """Each model's top grasp, and each floor's, on each test object at ``params.poses``
    random in-plane poses, executed in both domains; every model and floor sees the same
    pose and the same image.

    The images are rendered and the grasps predicted here; each object's attempts are then
    executed in one Ray task (``execute_attempts``).

    Returns
    -------
    attempts : one dict per (object, pose): ``seed``, ``object_id``, ``pose`` (yaw, offset),
        and per domain (``judge``, ``pybullet``) 0/1 success per model (``models``' order)
        and floor, with the judge's outcome per name under ``judge_outcome``
    """
    import ray

    from gmd.services.bench.grasp_net import network_input, predict_maps, top_grasp

    job = params.job_params()
    task = ray.remote(num_cpus=1)(execute_attempts)
    refs = []
    for k, object_id in enumerate(test_objects):
        tester = GraspTester(entries[object_id], job, Path(cache_dir) if cache_dir else None)
        planned = []
        for attempt in range(params.poses):
            rng = np.random.default_rng([seed, k, attempt])
            pose = InPlanePose.random(rng, params.max_offset)
            view = tester.view(pose, rng)
            x = network_input(view.depth, params.net)[None]
            grasps = {}
            for policy, net in models.items():
                grasp = top_grasp(predict_maps(net, x)[0], params.net, jaw_px)
                ((u, v),) = grasp.center
                grasps[policy] = {
                    "u": float(u),
                    "v": float(v),
                    "angle": float(grasp.angle[0]),
                    "width_px": float(grasp.width[0]),
                }
            for floor in FLOORS:
                grasps[floor] = floor_grasp(view, rng, job.gripper.max_opening, floor)
            planned.append({"attempt": attempt, "view": view, "grasps": grasps})
        refs.append(
            task.remote(entries[object_id], job, params.judge, cache_dir, planned, jaw_px, seed)
        )
    return [row for rows in ray.get(refs) for row in rows]


def execute_attempts(
    entry: CorpusEntry,
    job: JobParams,
    judge_params: JudgeParams,
    cache_dir: str | None,
    planned: list[dict[str, Any]],
    jaw_px: float,
    seed: int,
) -> list[dict[str, Any]]:
    """One object's planned attempts in both domains: PyBullet's nominal trial
    (``GraspTester.execute``) and one noisy attempt of the MuJoCo judge of the same world
    grasp, taken into the object's frame (``InPlanePose.to_object_frame``)."""
    tester, judge = _judge_for(entry, job, judge_params, cache_dir)
    # The noise of every attempt is drawn afresh, from the run's seed and the object.
    rng = object_rng(seed, f"quality-test:{entry.object_id}")
    rows = []
    for plan in planned:
        view: GraspView = plan["view"]
        row: dict[str, Any] = {
            "seed": seed,
            "object_id": entry.object_id,
            "pose": {"yaw": view.pose.yaw, "offset": list(view.pose.offset)},
            "pybullet": {},
            "judge": {},
            "judge_outcome": {},
        }
        for name, grasp in plan["grasps"].items():
            outcome = tester.execute(view, **grasp, jaw_px=jaw_px)
            row["pybullet"][name] = int(outcome.success)
            result = judge.attempt(
                view.pose.to_object_frame(outcome.center, outcome.phi),
                AttemptNoise.draw(judge_params, rng),
            )
            row["judge"][name] = int(result == "held")
            row["judge_outcome"][name] = result
        rows.append(row)
    return rows


def attempt_names(attempts: list[dict[str, Any]]) -> list[str]:
    """The models and then the floors the attempts tried, in their order."""
    return list(attempts[0]["judge"]) if attempts else list(FLOORS)


def summarise_attempts(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """Per domain: success rate with its 95 % Wilson interval per model and floor, every
    pair (a trained policy against any name after it) on the same attempts (wins, losses,
    exact sign test), and the success rate per group of objects."""
    names = attempt_names(attempts)
    models = [n for n in names if n not in FLOORS]
    summary: dict[str, Any] = {}
    for domain in DOMAINS:
        outcomes = {name: np.array([a[domain][name] for a in attempts], int) for name in names}
        rates = {}
        for name in names:
            low, high = wilson_interval(int(outcomes[name].sum()), len(outcomes[name]))
            rates[name] = {
                "successes": int(outcomes[name].sum()),
                "attempts": len(outcomes[name]),
                "rate": float(outcomes[name].mean()) if len(attempts) else 0.0,
                "interval_95": [low, high],
            }
        paired = {}
        for i, first in enumerate(models):
            for second in names[i + 1 :]:
                wins = int(((outcomes[first] == 1) & (outcomes[second] == 0)).sum())
                losses = int(((outcomes[first] == 0) & (outcomes[second] == 1)).sum())
                paired[f"{first} vs {second}"] = {
                    "wins": wins,
                    "losses": losses,
                    "sign_test_p": sign_test(wins, losses),
                }
        by_group = {}
        member = np.array([a.get("group", "?") for a in attempts], object)
        for group in dict.fromkeys(member):
            mine = member == group
            by_group[group] = {
                "attempts": int(mine.sum()),
                **{name: int(outcomes[name][mine].sum()) for name in names},
            }
        summary[domain] = {"rates": rates, "paired": paired, "by_group": by_group}
    return summary


def quality_goals(simulated: dict[str, Any], jaccard: dict[str, Any]) -> dict[str, bool | None]:
    """Issue 18's goals, fixed before the first full run: in the judge's domain hybrid
    above ε-only and above sim-success-only (more wins than losses, sign test p < 0.05),
    every trained policy at least 10 points above the centroid floor; the hybrid network's
    Jaccard against its own labels at least the paper's 74.2 %. A goal about a policy no
    network was trained on is None (not tested)."""
    judge = simulated["judge"]

    def beats(other: str) -> bool | None:
        pair = judge["paired"].get(f"hybrid vs {other}")
        if pair is None:
            return None
        return pair["wins"] > pair["losses"] and pair["sign_test_p"] < 0.05

    floor = judge["rates"]["centroid"]["rate"]
    models = [n for n in judge["rates"] if n not in FLOORS]
    return {
        "hybrid_above_epsilon": beats("epsilon"),
        "hybrid_above_sim_success": beats("sim_success"),
        "trained_10_points_above_centroid": all(
            judge["rates"][p]["rate"] >= floor + 0.10 for p in models
        ),
        "hybrid_jaccard_at_least_paper": (
            jaccard["hybrid"]["hybrid"] >= PAPER_JACCARD if "hybrid" in jaccard else None
        ),
    }


def _percent(share: dict[str, Any]) -> str:
    if share["estimate"] is None:
        return f"{'-':>22}"
    low, high = share["interval_95"]
    return f"{100 * share['estimate']:5.1f}% ({100 * low:4.1f}-{100 * high:5.1f}%)"


def format_table(report: dict[str, Any]) -> str:
    """The report as the plain-text tables ``gmd bench quality`` prints."""
    runs, job = report["runs"], report["job"]
    level = report["label_level"]
    simulated = report["simulated"]
    names = list(simulated["judge"]["rates"])
    costs, overlap = report["jobs"], report["hybrid_against_job"]
    lines = [
        f"{job['train_objects']} training and {job['test_objects']} unseen test objects "
        f"({len(job['failed'])} failed), {len(runs)} run(s); {report['test_images']} test "
        f"images in all; robust epsilon threshold {report['epsilon_threshold']['threshold']:.4g}",
        "",
        f"hybrid (full protocol): {costs['full']['filled_in']} grasps filled in; hybrid_job "
        f"(the factory's default, fill-in budget {report['params']['fill_in_budget']}): "
        f"{costs['factory']['filled_in']} filled in, {costs['factory']['unlabelled']} "
        f"unlabelled, {costs['factory']['trials']} trials, "
        f"{costs['factory']['cpu_seconds']:.0f} CPU-s; positives: {overlap['both']} in both, "
        f"{overlap['full_only']} full protocol only, {overlap['job_only']} hybrid_job only",
        "",
        f"labels against the judge ({len(level['sampled'])} grasps judged, "
        f"{level['attempts']} attempts; judge positives "
        f"{_percent(level['judge_positive_share'])} of all grasps)",
        f"{'policy':<12} {'judge accepts its positives':>28} {'rejects its negatives':>24} "
        f"{'agreement':>24}",
    ]
    for name in POLICIES:
        shares = level["policies"][name]
        lines.append(
            f"{name:<12} {_percent(shares['judge_accepts_positives']):>28} "
            f"{_percent(shares['judge_rejects_negatives']):>24} "
            f"{_percent(shares['agreement']):>24}"
        )
    lines += [
        "",
        f"{'group':<14} {'objects':>7} {'grasps':>8}  positive share: "
        + "  ".join(f"{p:>11}" for p in (*POLICIES, "judge")),
    ]
    for group, row in report["difficulty"].items():
        shares = [row[f"{p}_positive_share"] for p in POLICIES] + [row["judge_positive_share"]]
        lines.append(
            f"{group:<14} {row['objects']:>7} {row['grasps']:>8}                  "
            + "  ".join(f"{100 * v:10.1f}%" for v in shares)
        )
    lines += [
        "",
        f"{'trained on':<13} {'pos. share':>10}  "
        + "  ".join(f"{'J vs ' + p:>16}" for p in POLICIES)
        + "  "
        + "  ".join(f"{d + ' success (95 %)':>30}" for d in DOMAINS),
    ]
    for name in names:
        if name not in FLOORS:
            share = f"{100 * report['training'][name]['positive_share']:9.1f}%"
            jaccard = "  ".join(f"{100 * report['jaccard'][name][p]:15.1f}%" for p in POLICIES)
        else:
            share, jaccard = f"{'-':>10}", "  ".join(f"{'-':>16}" for _ in POLICIES)
        cells = []
        for domain in DOMAINS:
            sim = simulated[domain]["rates"][name]
            low, high = sim["interval_95"]
            cells.append(
                f"{sim['successes']:>4}/{sim['attempts']:<4} {100 * sim['rate']:5.1f}% "
                f"({100 * low:4.1f}-{100 * high:5.1f}%)"
            )
        lines.append(f"{name:<13} {share}  {jaccard}  " + "  ".join(f"{c:>30}" for c in cells))
    lines.append("")
    for run in runs:
        for domain in DOMAINS:
            rates = ", ".join(
                f"{name} {run['simulated'][domain]['rates'][name]['successes']}" for name in names
            )
            lines.append(
                f"seed {run['seed']} {domain}: successes of "
                f"{run['simulated'][domain]['rates'][names[0]]['attempts']}: {rates}"
            )
    lines.append("")
    for domain in DOMAINS:
        for pair, paired in simulated[domain]["paired"].items():
            lines.append(
                f"{domain}: {pair}: wins {paired['wins']}, losses {paired['losses']} "
                f"(sign test p = {paired['sign_test_p']:.3g})"
            )
    lines.append("")
    for goal, met in report["goals"].items():
        verdict = {
            True: "met",
            False: "not met",
            None: "not tested (no network trained on a policy it needs)",
        }[met]
        lines.append(f"goal {goal}: {verdict}")
    lines.append(
        f"paper: GR-ConvNet on its own data, Jaccard {100 * PAPER_JACCARD:.1f}%; "
        f"{report['seconds']['total']:.0f} s in all"
    )
    return "\n".join(lines)


def plot_quality(report: dict[str, Any], path: str | Path) -> None:
    """Two panels: success in each domain with 95 % intervals, and the Jaccard matrix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    simulated = report["simulated"]
    names = list(simulated["judge"]["rates"])
    models = [n for n in names if n not in FLOORS]
    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4.4))
    x = np.arange(len(names))
    width = 0.38
    for k, domain in enumerate(DOMAINS):
        rates = np.array([100 * simulated[domain]["rates"][n]["rate"] for n in names])
        # Clipped at 0: the interval's ends can round a hair past the rate at 0 % and 100 %.
        bounds = np.array([simulated[domain]["rates"][n]["interval_95"] for n in names]) * 100
        errors = np.clip(np.array([rates - bounds[:, 0], bounds[:, 1] - rates]), 0, None)
        left.bar(
            x + (k - 0.5) * width,
            rates,
            width,
            yerr=errors,
            capsize=3,
            label={"judge": "MuJoCo judge, noisy", "pybullet": "PyBullet, nominal"}[domain],
        )
    left.set_xticks(x, [n.replace("_", "\n") for n in names])
    left.set_ylabel("grasp success on unseen objects (%)")
    left.set_ylim(0, 110)
    left.legend(fontsize=8, loc="upper right")
    left.set_title(
        f"top grasp, {simulated['judge']['rates'][names[0]]['attempts']} attempts per model "
        f"and domain, {len(report['runs'])} run(s)"
    )
    width = 0.8 / len(POLICIES)
    x = np.arange(len(models))
    for k, labels in enumerate(POLICIES):
        values = [100 * report["jaccard"][model][labels] for model in models]
        offset = (k - (len(POLICIES) - 1) / 2) * width
        right.bar(x + offset, values, width, label=f"against {labels} labels")
    right.axhline(100 * PAPER_JACCARD, color="k", lw=0.8, ls="--", label="paper, GR-ConvNet")
    right.set_xticks(x, [f"trained on\n{p}" for p in models])
    right.set_ylabel("Jaccard accuracy on unseen objects (%)")
    # Headroom above 100 % keeps the legend off the bars.
    right.set_ylim(0, 125)
    right.set_yticks(range(0, 101, 20))
    right.legend(fontsize=8, loc="upper center", ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
