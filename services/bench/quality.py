"""``gmd bench quality``: does hybrid labelling give better training data (§5, Table 3)?

One job annotates a corpus once, with the metrics every policy needs computed for every
grasp. The objects are split into training and unseen test objects, and the training
images are labelled three ways from the same grasps:

- ``hybrid``: the factory's evaluator (coarse tree, then XGBoost and SVM), the ``label``
  column;
- ``epsilon``: Dex-Net 2.0's rule, robust ε-quality (the ``robust_epsilon`` metric) at or above a
  threshold, the best ROC point against the shipped reference set (the rule of the
  evaluator comparison, ``gmd evaluator report``);
- ``sim_success``: Jacquard's rule, the nominal simulated trial succeeded.

The same network, from the same initial weights and batch order, is trained on each and
tested on the unseen objects by the rectangle metric against every policy's labels and by
executing its top grasp in PyBullet on the objects placed at random in-plane poses. A
fourth row, ``centroid``, is a floor for the simulated test: the centre of the object's
pixels with a random axis.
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
from scipy.stats import binomtest

from gmd.evaluator.expert_set import default_reference_path
from gmd.evaluator.training import best_roc_threshold
from gmd.schema.evaluation import jaccard_accuracy
from gmd.schema.export import object_mask
from gmd.schema.files import atomic_write_json
from gmd.schema.grasps import PlanarGrasps
from gmd.schema.loader import GraspImageDataset, grasp_targets, split_by_object
from gmd.schema.metrics import resolve_groups
from gmd.schema.reader import open_dataset
from gmd.services.coordinator import run_job
from gmd.workers.corpus import CorpusEntry, random_objects
from gmd.workers.grasp_execution import GraspTester, InPlanePose
from gmd.workers.pipeline import JobParams, grasps_metrics
from gmd.workers.rendering import CameraParams
from gmd.workers.sampling import SamplingParams

POLICIES = ("hybrid", "epsilon", "sim_success")
BASELINE = "centroid"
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


@dataclass(frozen=True)
class QualityParams:
    """What the experiment annotates, trains and tests; ``quick()`` is the CI size.

    Attributes
    ----------
    first_object, n_objects : pybullet_data random_urdfs ids (from 100 up the shipped
        evaluator's reference set has not seen them)
    test_share : share of the objects held out, whole objects (``split_by_object``)
    grid_step, n_angles : candidate density; n_views, image_size, fov_deg : the images.
        A 30° field of view makes the 12 cm objects a third of a 160 px image.
    poses : simulated grasp attempts per test object, each at a random in-plane pose
    max_offset : metres, the largest shift of a pose (the yaw is uniform)
    net : network and training schedule
    seeds : one run per seed, each its own split of the objects, initial weights, batch
        order and test poses; the report pools them (one split of 10 test objects is too
        few to rank the policies: their order changed between seeds 0 and 1)
    job_seed : the annotation job's seed; apart from ``seeds`` so that other training
        seeds reuse the annotated dataset
    """

    first_object: int = 100
    n_objects: int = 40
    test_share: float = 0.25
    grid_step: float = 0.01
    n_angles: int = 10
    n_views: int = 8
    image_size: int = 160
    fov_deg: float = 30.0
    poses: int = 10
    max_offset: float = 0.03
    net: NetParams = field(default_factory=NetParams)
    seeds: tuple[int, ...] = (0, 1, 2)
    job_seed: int = 0

    @classmethod
    def quick(cls, **changes: Any) -> QualityParams:
        """A handful of objects, coarse grids, small images and two epochs: about two
        minutes on two cores, every step of the full run."""
        quick = cls(
            n_objects=4,
            test_share=0.25,
            grid_step=0.02,
            n_angles=6,
            n_views=3,
            image_size=96,
            poses=3,
            net=NetParams(epochs=2, width_scale=48.0),
            seeds=(0,),
        )
        return dataclasses.replace(quick, **changes)

    def job_params(self) -> JobParams:
        """The job: every grasp gets the groups the two single-metric policies need (the
        hybrid labels are the lazy evaluator's, unchanged by them)."""
        camera = CameraParams(
            n_views=self.n_views,
            width=self.image_size,
            height=self.image_size,
            fov_deg=self.fov_deg,
        )
        return JobParams(
            sampling=SamplingParams(grid_step=self.grid_step, n_angles=self.n_angles),
            camera=camera,
            seed=self.job_seed,
            shard_size=1,
            groups=resolve_groups("robust_priori,trial"),
        )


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


def policy_labellers(
    epsilons: dict[str, tuple[np.ndarray, np.ndarray]], threshold: float
) -> dict[str, Callable[[pa.Table], np.ndarray]]:
    """Each policy as a ``GraspImageDataset`` labeller of one image's grasp rows."""

    def hybrid(rows: pa.Table) -> np.ndarray:
        return rows.column("label").to_numpy()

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

    return {"hybrid": hybrid, "epsilon": epsilon, "sim_success": sim_success}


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

    The dataset goes to ``out_dir/dataset`` and is reused by a rerun with the same
    parameters (its committed shards are skipped), so only training and testing repeat.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    seconds: dict[str, float] = {}
    job = params.job_params()
    entries = random_objects(params.first_object, params.n_objects)
    by_id = {e.object_id: e for e in entries}

    log(f"annotating {len(entries)} objects")
    mark = time.perf_counter()
    progress = run_job(entries, out_dir / "dataset", job, workers, cache_dir=cache_dir)
    seconds["annotate"] = time.perf_counter() - mark
    dataset = open_dataset(str(out_dir / "dataset"))
    objects = dataset.objects()
    ok = objects.filter(pc.equal(objects["status"], "ok")).column("object_id").to_pylist()
    failed = sorted(set(by_id) - set(ok))

    log("robust epsilon of every grasp")
    mark = time.perf_counter()
    threshold = epsilon_threshold()
    epsilons = robust_epsilons(dataset, by_id, job)
    seconds["robust_epsilon"] = time.perf_counter() - mark
    labellers = policy_labellers(epsilons, threshold["threshold"])

    runs = []
    for seed in params.seeds:
        log(f"seed {seed}")
        runs.append(_one_split(params, seed, dataset, ok, by_id, labellers, cache_dir, log))
    seconds["train"] = sum(t["seconds"] for r in runs for t in r["training"].values())
    seconds["simulate"] = sum(r["seconds_simulate"] for r in runs)
    seconds["total"] = time.perf_counter() - started
    attempts = [a for r in runs for a in r["attempts"]]
    images = sum(r["test_images"] for r in runs)
    report = {
        "benchmark": "quality",
        "params": dataclasses.asdict(params),
        "dataset": str((out_dir / "dataset").resolve()),
        "job": {
            "objects": progress.done,
            "failed": failed,
            "grasps": progress.grasps,
            "images": progress.images,
        },
        "epsilon_threshold": threshold,
        # Over every seed: attempts pooled, Jaccard weighted by each run's test images.
        "test_images": images,
        "training": {
            p: {
                "positive_share": float(np.mean([r["training"][p]["positive_share"] for r in runs]))
            }
            for p in POLICIES
        },
        "jaccard": {
            model: {
                labels: sum(r["jaccard"][model][labels] * r["test_images"] for r in runs) / images
                for labels in POLICIES
            }
            for model in POLICIES
        },
        "simulated": summarise_attempts(attempts),
        "runs": runs,
        "paper": {"jaccard_gr_convnet": PAPER_JACCARD},
        "seconds": seconds,
    }
    atomic_write_json(out_dir / "quality.json", report)
    plot_quality(report, out_dir / "quality.png")
    return report


def _one_split(
    params: QualityParams,
    seed: int,
    dataset,
    objects: list[str],
    entries: dict[str, CorpusEntry],
    labellers: dict[str, Callable[[pa.Table], np.ndarray]],
    cache_dir: str | None,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """One split of the objects (seeded), three networks trained, both tests run."""
    from gmd.services.bench.grasp_net import (
        network_input,
        predict_maps,
        target_array,
        top_grasp,
        train_network,
    )

    split = split_by_object(
        objects, {"train": 1 - params.test_share, "test": params.test_share}, seed
    )
    if not split["train"] or not split["test"]:
        raise RuntimeError(
            f"{len(objects)} objects annotated: too few for a train and a test split"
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
    jaw_px = float(np.median(np.concatenate([g.jaw for g in labelled["train"]["hybrid"]])))

    models, training = {}, {}
    for policy in POLICIES:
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
    predicted_maps = {p: predict_maps(models[p], inputs["test"]) for p in POLICIES}
    predictions = {
        p: [top_grasp(m, net_params, jaw_px) for m in predicted_maps[p]] for p in POLICIES
    }
    jaccard = {
        model: {
            labels: jaccard_accuracy(predictions[model], labelled["test"][labels])
            for labels in POLICIES
        }
        for model in POLICIES
    }

    log(f"simulated grasps: {len(split['test'])} objects x {params.poses} poses")
    mark = time.perf_counter()
    attempts = simulated_attempts(
        params, seed, params.job_params(), split["test"], entries, models, jaw_px, cache_dir
    )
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


def _baseline_grasp(view, rng: np.random.Generator, max_opening: float) -> dict[str, float]:
    """The centre of the object's pixels and a uniformly random axis, opened fully."""
    mask = object_mask(view.depth, view.intrinsics, view.extrinsics)
    h, w = view.depth.shape
    v, u = np.argwhere(mask).mean(axis=0) if mask.any() else ((h - 1) / 2, (w - 1) / 2)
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
    job: JobParams,
    test_objects: list[str],
    entries: dict[str, CorpusEntry],
    models: dict[str, Any],
    jaw_px: float,
    cache_dir: str | None = None,
) -> list[dict[str, Any]]:
    """Each model's top grasp executed on each test object at ``params.poses`` random
    in-plane poses; every model and the baseline see the same pose and the same image.

    Returns
    -------
    attempts : one dict per (object, pose): ``object_id``, ``pose`` (yaw, offset) and
        0/1 success per model and for ``BASELINE``
    """
    from gmd.services.bench.grasp_net import network_input, predict_maps, top_grasp

    attempts = []
    for k, object_id in enumerate(test_objects):
        tester = GraspTester(entries[object_id], job, Path(cache_dir) if cache_dir else None)
        for attempt in range(params.poses):
            rng = np.random.default_rng([seed, k, attempt])
            pose = InPlanePose.random(rng, params.max_offset)
            view = tester.view(pose, rng)
            x = network_input(view.depth, params.net)[None]
            row: dict[str, Any] = {
                "seed": seed,
                "object_id": object_id,
                "pose": {"yaw": pose.yaw, "offset": list(pose.offset)},
            }
            for policy, net in models.items():
                grasp = top_grasp(predict_maps(net, x)[0], params.net, jaw_px)
                ((u, v),) = grasp.center
                outcome = tester.execute(
                    view, u, v, float(grasp.angle[0]), float(grasp.width[0]), jaw_px
                )
                row[policy] = int(outcome.success)
            baseline = _baseline_grasp(view, rng, job.gripper.max_opening)
            row[BASELINE] = int(tester.execute(view, **baseline, jaw_px=jaw_px).success)
            attempts.append(row)
    return attempts


def summarise_attempts(attempts: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % Wilson interval per model, and hybrid against each other
    policy on the same attempts (wins, losses, exact sign test)."""
    summary: dict[str, Any] = {}
    for name in (*POLICIES, BASELINE):
        outcomes = np.array([a[name] for a in attempts], int)
        low, high = wilson_interval(int(outcomes.sum()), len(outcomes))
        summary[name] = {
            "successes": int(outcomes.sum()),
            "attempts": len(outcomes),
            "rate": float(outcomes.mean()) if len(outcomes) else 0.0,
            "interval_95": [low, high],
        }
    hybrid = np.array([a["hybrid"] for a in attempts], int)
    for name in (*POLICIES[1:], BASELINE):
        other = np.array([a[name] for a in attempts], int)
        wins, losses = (
            int(((hybrid == 1) & (other == 0)).sum()),
            int(((hybrid == 0) & (other == 1)).sum()),
        )
        summary[name]["hybrid_against_it"] = {
            "wins": wins,
            "losses": losses,
            "sign_test_p": sign_test(wins, losses),
        }
    return summary


def format_table(report: dict[str, Any]) -> str:
    """The report as the plain-text table ``gmd bench quality`` prints."""
    runs = report["runs"]
    lines = [
        f"{len(runs)} split(s) of {report['job']['objects']} objects, each "
        f"{len(runs[0]['train_objects'])} training and {len(runs[0]['test_objects'])} unseen "
        f"test objects; {report['test_images']} test images in all; robust epsilon threshold "
        f"{report['epsilon_threshold']['threshold']:.4g}",
        "",
        f"{'trained on':<12} {'pos. share':>10}  "
        + "  ".join(f"{'J vs ' + p:>16}" for p in POLICIES)
        + f"  {'sim success':>11}  {'95 % interval':>13}",
    ]
    simulated = report["simulated"]
    for name in (*POLICIES, BASELINE):
        sim = simulated[name]
        low, high = sim["interval_95"]
        if name in POLICIES:
            share = f"{100 * report['training'][name]['positive_share']:9.1f}%"
            jaccard = "  ".join(f"{100 * report['jaccard'][name][p]:15.1f}%" for p in POLICIES)
        else:
            share, jaccard = f"{'-':>10}", "  ".join(f"{'-':>16}" for _ in POLICIES)
        lines.append(
            f"{name:<12} {share}  {jaccard}  "
            f"{sim['successes']:>4}/{sim['attempts']:<4} {100 * sim['rate']:5.1f}%"
            f"  {100 * low:5.1f}-{100 * high:5.1f}%"
        )
    lines.append("")
    for run in runs:
        rates = ", ".join(
            f"{name} {run['simulated'][name]['successes']}/{run['simulated'][name]['attempts']}"
            for name in (*POLICIES, BASELINE)
        )
        lines.append(f"seed {run['seed']}: simulated success {rates}")
    lines.append("")
    for name in (*POLICIES[1:], BASELINE):
        paired = simulated[name]["hybrid_against_it"]
        lines.append(
            f"hybrid against {name}: succeeds where it fails {paired['wins']}x, fails where it "
            f"succeeds {paired['losses']}x (sign test p = {paired['sign_test_p']:.3g})"
        )
    lines.append(
        f"paper: GR-ConvNet on its own data, Jaccard {100 * PAPER_JACCARD:.1f}%; "
        f"{report['seconds']['total']:.0f} s in all"
    )
    return "\n".join(lines)


def plot_quality(report: dict[str, Any], path: str | Path) -> None:
    """Two panels: simulated success with 95 % intervals, and the Jaccard matrix as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = (*POLICIES, BASELINE)
    simulated = report["simulated"]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    rates = np.array([100 * simulated[n]["rate"] for n in names])
    # Clipped at 0: the interval's ends can round a hair past the rate at 0 % and 100 %.
    bounds = np.array([simulated[n]["interval_95"] for n in names]) * 100
    errors = np.clip(np.array([rates - bounds[:, 0], bounds[:, 1] - rates]), 0, None)
    left.bar(names, rates, yerr=errors, capsize=4, color=["C0", "C1", "C2", "0.6"])
    left.set_ylabel("simulated grasp success on unseen objects (%)")
    left.set_ylim(0, 100)
    left.set_title(
        f"top grasp, {simulated['hybrid']['attempts']} attempts per model, "
        f"{len(report['runs'])} split(s)"
    )
    width = 0.27
    x = np.arange(len(POLICIES))
    for k, labels in enumerate(POLICIES):
        values = [100 * report["jaccard"][model][labels] for model in POLICIES]
        right.bar(x + (k - 1) * width, values, width, label=f"against {labels} labels")
    right.axhline(100 * PAPER_JACCARD, color="k", lw=0.8, ls="--", label="paper, GR-ConvNet")
    right.set_xticks(x, [f"trained on\n{p}" for p in POLICIES])
    right.set_ylabel("Jaccard accuracy on unseen objects (%)")
    # Headroom above 100 % keeps the legend off the bars.
    right.set_ylim(0, 125)
    right.set_yticks(range(0, 101, 20))
    right.legend(fontsize=8, loc="upper center", ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
