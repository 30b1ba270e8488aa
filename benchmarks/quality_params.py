"""What the quality experiment annotates, trains and tests (``QualityParams``), and the
network's size and schedule (``NetParams``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gmd.benchmarks.quality_policies import POLICIES
from gmd.workers.judge import JudgeParams
from gmd.workers.params import JobParams
from gmd.workers.preparation import PrepareParams
from gmd.workers.rendering import CameraParams


@dataclass(frozen=True)
class NetParams:
    """Network size, its input crop and training schedule.

    Attributes
    ----------
    channels : width of the stem; the two stride-2 stages double it twice (8 with 2 blocks:
        58.7 k weights, GG-CNN's size, so that hundreds of objects train on a CPU)
    residual_blocks : blocks at a quarter of the crop's resolution (GR-ConvNet has 5)
    crop : pixels, the side of the square the network sees, centred on the object's pixels
        (a multiple of 4); 0 for the whole image
    epochs, batch_size, learning_rate : Adam, GR-ConvNet's optimiser, at a fixed rate
    unlabelled_weight : the quality loss's weight on pixels no grasp vouches for (a positive
        or an explicit negative rectangle weighs 1); the angle and width losses count only
        where a positive painted
    width_scale : pixels that map to a width target of 1
    depth_clip : metres; depth is centred on the image's median and clipped to ± this,
        then divided by it, so the input is in [-1, 1]
    seed : the weights' initialisation and the batch order
    """

    channels: int = 8
    residual_blocks: int = 2
    crop: int = 80
    epochs: int = 30
    batch_size: int = 16
    learning_rate: float = 2e-3
    unlabelled_weight: float = 0.1
    width_scale: float = 80.0
    depth_clip: float = 0.1
    seed: int = 0


def experiment_preparation() -> PrepareParams:
    # Every object keeps the size the experiment's corpora give it (the adversarial kind at
    # the gripper's opening, everything else at realistic sizes, ``experiment_corpus``);
    # only footprints wider than the whole opening shrink: the default fit (80 % of it)
    # would shrink a 10 cm ring until it can be grasped across, undoing the "wide" recipe.
    return PrepareParams(target_size=0.0, fit_fraction=1.0)


@dataclass(frozen=True)
class QualityParams:
    """What the experiment annotates, trains and tests; ``quick()`` is the CI size.

    Attributes
    ----------
    train_corpus, test_corpus : corpus specs (``experiment_corpus``), joined by ``+``. With
        ``test_corpus`` None the training corpus is split by object instead, ``test_share``
        of it held out, another split per seed. Generated kinds of one seed share their
        shapes, so a test seed may not be a training seed (``bench_quality`` refuses)
    prepare : how every object is prepared (see ``experiment_preparation``)
    grid_step, n_angles : candidate density; n_views, image_size, fov_deg : the images.
        A 30° field of view makes a 10 cm object about a third of a 160 px image
    operating_point, fill_in, fill_in_budget : the annotation job's fine verdict and fill-in
        (the dense recipe: ranked, at the training point, 48 grasps an object)
    poses : test images per test object and seed, each at a random in-plane pose, in each
        domain; every model and floor tries ``top_k`` distinct grasps in each
    top_k : the distinct grasps scored per image (the first is the top grasp)
    max_offset : metres, the largest shift of a pose (the yaw is uniform)
    net : network, crop and training schedule
    seeds : one run per seed, each with its own initial weights, batch order and test poses
        (and its own split when the test corpus is the training corpus); the report pools
        them
    job_seed : the annotation job's seed; apart from ``seeds`` so that other training
        seeds reuse the annotated dataset
    label_sample : grasps the judge labels per cell of the ways the policies can label a
        grasp (fewer where a cell has fewer), for the label-level comparison
    judge : the independent judge: its noise, its attempts per labelled grasp and its
        threshold for the label-level comparison; one attempt per test grasp
    trained : the policies a network is trained on (every policy is compared at the
        label level regardless)
    """

    train_corpus: str = "adversarial:50:1+realistic:50:3+random_urdfs:200:120"
    test_corpus: str | None = "adversarial:15:2+realistic:20:4+household"
    test_share: float = 0.25
    prepare: PrepareParams = field(default_factory=experiment_preparation)
    grid_step: float = 0.015
    n_angles: int = 10
    n_views: int = 8
    image_size: int = 160
    fov_deg: float = 30.0
    operating_point: str = "training"
    fill_in: str = "ranked"
    fill_in_budget: int = 48
    poses: int = 8
    top_k: int = 5
    max_offset: float = 0.03
    net: NetParams = field(default_factory=NetParams)
    seeds: tuple[int, ...] = (0, 1, 2)
    job_seed: int = 0
    label_sample: int = 40
    judge: JudgeParams = field(default_factory=JudgeParams)
    trained: tuple[str, ...] = POLICIES

    def __post_init__(self) -> None:
        unknown = [p for p in self.trained if p not in POLICIES]
        if unknown or not self.trained or len(set(self.trained)) < len(self.trained):
            raise ValueError(
                f"trained policies must be distinct names of {', '.join(POLICIES)}; "
                f"got {', '.join(self.trained) or 'none'}"
            )
        if self.fill_in_budget < 0:
            raise ValueError("fill_in_budget is a count of grasps (0 for no budget)")
        if self.top_k < 1 or self.net.crop % 4 or self.net.crop < 0:
            raise ValueError("top_k must be at least 1 and the crop a multiple of 4 (0: none)")
        # In POLICIES' order, so that a pair of models is always named the same way.
        object.__setattr__(self, "trained", tuple(p for p in POLICIES if p in self.trained))

    @classmethod
    def quick(cls, **changes: Any) -> QualityParams:
        """Six objects of three sizes, coarse grids, small images, two epochs, a judge of
        four attempts and a network for every policy: every step of the full run in a few
        minutes on two cores."""
        quick = cls(
            train_corpus="adversarial:2:11+realistic:1:13",
            test_corpus="adversarial:1:12+realistic:2:14",
            grid_step=0.02,
            n_angles=6,
            n_views=3,
            image_size=96,
            poses=2,
            top_k=2,
            net=NetParams(epochs=2, crop=48, width_scale=48.0),
            seeds=(0,),
            label_sample=2,
            judge=JudgeParams(attempts=4),
        )
        return dataclasses.replace(quick, **changes)

    def job_params(self, **options: Any) -> JobParams:
        """The annotation job: a plain job with the dense recipe's options (its labels,
        calibrated quality and kept negatives are what the networks learn from), and any
        other job ``options`` (the scenes' ``scene_objects`` and ``scenes``)."""
        return JobParams.of(
            grid_step=self.grid_step,
            angles=self.n_angles,
            views=self.n_views,
            image_size=self.image_size,
            target_size=self.prepare.target_size,
            seed=self.job_seed,
            shard_size=1,
            fill_in=self.fill_in,
            fill_in_budget=self.fill_in_budget,
            operating_point=self.operating_point,
            prepare=self.prepare,
            camera=CameraParams(fov_deg=self.fov_deg),
            **options,
        )
