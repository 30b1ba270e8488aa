"""A small GR-ConvNet-style grasp detector, for measuring what a dataset teaches (§5).

The network maps a depth image to four maps of the image's size, as GR-ConvNet (Kumra et
al. 2020) and GG-CNN do: grasp quality, cos 2θ, sin 2θ and opening width. It keeps
GR-ConvNet's shape (a 9x9 stem, two stride-2 convolutions, residual blocks, two transposed
convolutions back up, one 3x3 head per map) at GG-CNN's size (58.7 k weights by
default), and it sees a crop of the image around the object, so that four of them train on
hundreds of objects in minutes on two CPU cores. The quality loss is weighted: pixels a
positive or an explicit negative vouches for count fully, the rest a little (a map of
positives alone cannot tell "known bad" from "never labelled"). Needs PyTorch
(``pip install 'gmd-factory[train]'``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from torch import nn
from torch.nn import functional

from gmd.benchmarks.quality_params import NetParams
from gmd.schema.export import object_mask
from gmd.schema.grasps import PlanarGrasps

MAPS = ("quality", "cos", "sin", "width")
# The training target's channels: the maps, then where a positive painted and where any
# grasp (positive or explicit negative) vouches for the pixel.
TARGETS = (*MAPS, "positive", "labelled")


class _Residual(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x):
        return functional.relu(x + self.body(x))


def _conv(c_in: int, c_out: int, kernel: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class GraspNet(nn.Module):
    """Depth (b, 1, h, w) to maps (b, 4, h, w): quality, cos 2θ, sin 2θ, width; h and w
    must be multiples of 4."""

    def __init__(self, channels: int = 16, residual_blocks: int = 3):
        super().__init__()
        c = channels
        self.down = nn.Sequential(
            _conv(1, c, 9),
            # Even kernels with padding 1 halve exactly and the transposed ones double back.
            _conv(c, 2 * c, 4, stride=2),
            _conv(2 * c, 4 * c, 4, stride=2),
        )
        self.middle = nn.Sequential(*(_Residual(4 * c) for _ in range(residual_blocks)))
        self.up = nn.Sequential(
            nn.ConvTranspose2d(4 * c, 2 * c, 4, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(2 * c),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
        )
        self.heads = nn.Conv2d(c, len(MAPS), 3, padding=1)

    def forward(self, depth):
        maps = self.heads(self.up(self.middle(self.down(depth))))
        quality, cos, sin, width = maps.unbind(dim=1)
        # Quality and width in [0, 1] and the angle pair in [-1, 1], as their targets are.
        return torch.stack(
            [torch.sigmoid(quality), torch.tanh(cos), torch.tanh(sin), torch.sigmoid(width)], 1
        )


def network_input(depth: np.ndarray, params: NetParams) -> np.ndarray:
    """(h, w) float32 metres to the network's input: centred on the median of the pixels
    that hit something, clipped and scaled to [-1, 1]; misses (0) become 0 after centring."""
    depth = np.asarray(depth, np.float32)
    hit = depth > 0
    centre = float(np.median(depth[hit])) if hit.any() else 0.0
    centred = np.where(hit, depth - centre, 0.0)
    return (np.clip(centred, -params.depth_clip, params.depth_clip) / params.depth_clip).astype(
        np.float32
    )


def target_array(targets: dict[str, np.ndarray], params: NetParams) -> np.ndarray:
    """The (6, h, w) float32 training target (``TARGETS``) from
    ``gmd.schema.loader.grasp_targets`` maps."""
    positive = (targets["quality"] > 0).astype(np.float32)
    return np.stack(
        [
            targets["quality"],
            targets["cos"],
            targets["sin"],
            np.clip(targets["width"] / params.width_scale, 0.0, 1.0),
            positive,
            np.maximum(positive, targets["negative"]),
        ]
    ).astype(np.float32)


def crop_origin(
    depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, size: int
) -> tuple[int, int]:
    """(row, column) of the top-left corner of the ``size`` px square centred on the
    object's pixels (the image's centre where none show), kept inside the image; (0, 0)
    for ``size`` 0, the whole image."""
    h, w = depth.shape
    if size == 0 or size >= min(h, w):
        return 0, 0
    pixels = np.argwhere(object_mask(depth, intrinsics, extrinsics))
    v, u = pixels.mean(axis=0) if len(pixels) else ((h - 1) / 2, (w - 1) / 2)
    top = int(np.clip(round(v - size / 2), 0, h - size))
    left = int(np.clip(round(u - size / 2), 0, w - size))
    return top, left


def cropped(image: np.ndarray, origin: tuple[int, int], size: int) -> np.ndarray:
    """The ``size`` px square of an image (..., h, w) at ``origin``; the image for 0."""
    if size == 0:
        return image
    top, left = origin
    return image[..., top : top + size, left : left + size]


def turn_and_mirror(inputs: torch.Tensor, targets: torch.Tensor, turns: int, mirror: bool):
    """Batches (b, 1, h, w) and (b, 4, h, w) turned by ``turns`` quarter turns
    (``torch.rot90`` over the image axes), then mirrored left to right, with the angle
    maps following the grasps.

    A quarter turn adds ±90° to every grasp axis, so 2θ moves by 180° and cos and sin both
    change sign; a mirror sends θ to −θ, so sin changes sign. Channels after the four maps
    (the masks of ``TARGETS``) only move.
    """
    inputs, targets = inputs.rot90(turns, (2, 3)), targets.rot90(turns, (2, 3))
    sign = torch.ones(targets.shape[1])
    if turns % 2:
        sign[1:3] = -1
    if mirror:
        inputs, targets = inputs.flip(3), targets.flip(3)
        sign[2] *= -1
    return inputs, targets * sign.view(1, -1, 1, 1)


def _augment(inputs: torch.Tensor, targets: torch.Tensor, generator: torch.Generator):
    turns = int(torch.randint(0, 4, (1,), generator=generator))
    mirror = bool(torch.randint(0, 2, (1,), generator=generator))
    return turn_and_mirror(inputs, targets, turns, mirror)


def grasp_loss(predicted: torch.Tensor, target: torch.Tensor, params: NetParams) -> torch.Tensor:
    """GR-ConvNet's smooth L1 per map, masked and weighted: the quality map over every
    pixel, weighted 1 where a grasp vouches for it and ``params.unlabelled_weight``
    elsewhere; the angle and width maps only where a positive painted (elsewhere they mean
    nothing)."""
    quality, cos, sin, width, positive, labelled = target.unbind(dim=1)
    weight = params.unlabelled_weight + (1.0 - params.unlabelled_weight) * labelled
    error = functional.smooth_l1_loss(predicted[:, 0], quality, reduction="none")
    loss = (error * weight).sum() / weight.sum().clamp(min=1e-6)
    painted = positive.sum().clamp(min=1.0)
    for channel, wanted in ((1, cos), (2, sin), (3, width)):
        error = functional.smooth_l1_loss(predicted[:, channel], wanted, reduction="none")
        loss = loss + (error * positive).sum() / painted
    return loss


def train_network(
    inputs: np.ndarray, targets: np.ndarray, params: NetParams = NetParams()
) -> tuple[GraspNet, list[float]]:
    """Train a GraspNet on images and targets with ``grasp_loss``.

    Parameters
    ----------
    inputs : (n, h, w) float32, ``network_input`` images
    targets : (n, 6, h, w) float32, ``target_array`` maps
    params : NetParams

    Returns
    -------
    net : the trained network, in eval mode
    losses : mean training loss of each epoch
    """
    torch.manual_seed(params.seed)
    generator = torch.Generator().manual_seed(params.seed)
    net = GraspNet(params.channels, params.residual_blocks)
    optimiser = torch.optim.Adam(net.parameters(), lr=params.learning_rate)
    x_all = torch.from_numpy(np.ascontiguousarray(inputs[:, None]))
    y_all = torch.from_numpy(np.ascontiguousarray(targets))
    losses = []
    net.train()
    for _ in range(params.epochs):
        order = torch.randperm(len(x_all), generator=generator)
        total = 0.0
        for start in range(0, len(order), params.batch_size):
            batch = order[start : start + params.batch_size]
            x, y = _augment(x_all[batch], y_all[batch], generator)
            loss = grasp_loss(net(x), y, params)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(batch)
        losses.append(total / len(x_all))
    return net.eval(), losses


@torch.no_grad()
def predict_maps(net: GraspNet, inputs: np.ndarray) -> np.ndarray:
    """(n, h, w) network inputs to (n, 4, h, w) float32 maps."""
    return net(torch.from_numpy(np.ascontiguousarray(inputs[:, None], np.float32))).numpy()


def top_grasps(
    maps: np.ndarray,
    params: NetParams,
    jaw_px: float,
    k: int = 1,
    blur: float = 1.0,
    min_distance: float = 6.0,
    allowed: np.ndarray | None = None,
) -> PlanarGrasps:
    """The ``k`` best distinct grasps of one image's predicted maps, best first.

    The quality map is smoothed with a Gaussian of ``blur`` pixels (GR-ConvNet uses 2 on
    300 px images); its maximum is the first centre, as GR-ConvNet picks it, and each next
    one is the maximum outside ``min_distance`` px of those already taken. The angle is half
    the angle of the (cos, sin) pair at a centre and the width is read back in pixels.
    ``allowed`` ((h, w) bool), when given and not empty, limits the centres to its pixels.

    Returns
    -------
    grasps : PlanarGrasps of ``k`` grasps (jaw ``jaw_px``) with their quality
    """
    quality = gaussian_filter(maps[0], blur)
    free = np.ones(quality.shape, bool)
    if allowed is not None and allowed.any():
        free &= allowed
    rows, cols = np.indices(quality.shape)
    u, v, angle, width, score = [], [], [], [], []
    for _ in range(k):
        row, col = np.unravel_index(int(np.argmax(np.where(free, quality, -np.inf))), quality.shape)
        free &= (rows - row) ** 2 + (cols - col) ** 2 > min_distance**2
        u.append(col)
        v.append(row)
        angle.append(0.5 * math.atan2(float(maps[2, row, col]), float(maps[1, row, col])))
        width.append(max(float(maps[3, row, col]) * params.width_scale, 1.0))
        score.append(float(np.clip(quality[row, col], 0, 1)))
    return PlanarGrasps.from_arrays(u, v, angle, width, [jaw_px] * k, quality=score)
