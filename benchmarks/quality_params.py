"""What the quality experiment annotates, trains and tests (``QualityParams``), and the
network's size and schedule (``NetParams``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gmd.benchmarks.quality_policies import PAPER_POLICIES, POLICIES
from gmd.workers.job import JOB_DEFAULTS
from gmd.workers.judge import JudgeParams
from gmd.workers.params import JobParams
from gmd.workers.preparation import PrepareParams
from gmd.workers.rendering import CameraParams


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
