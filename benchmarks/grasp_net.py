"""A small GR-ConvNet-style grasp detector, for measuring what a dataset teaches (§5).

The network maps a depth image to four maps of the image's size, as GR-ConvNet (Kumra et
al. 2020) and GG-CNN do: grasp quality, cos 2θ, sin 2θ and opening width. It keeps
GR-ConvNet's shape (a 9x9 stem, two stride-2 convolutions, residual blocks, two transposed
convolutions back up, one 3x3 head per map) with fewer channels, so that training three of
them fits in minutes on two CPU cores. Needs PyTorch (``pip install 'gmd-factory[train]'``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from torch import nn
from torch.nn import functional

from gmd.benchmarks.quality_params import NetParams
from gmd.schema.grasps import PlanarGrasps

MAPS = ("quality", "cos", "sin", "width")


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
    """The (4, h, w) float32 training target from ``gmd.schema.loader.grasp_targets`` maps."""
    return np.stack(
        [
            targets["quality"],
            targets["cos"],
            targets["sin"],
            np.clip(targets["width"] / params.width_scale, 0.0, 1.0),
        ]
    ).astype(np.float32)


def turn_and_mirror(inputs: torch.Tensor, targets: torch.Tensor, turns: int, mirror: bool):
    """Batches (b, 1, h, w) and (b, 4, h, w) turned by ``turns`` quarter turns
    (``torch.rot90`` over the image axes), then mirrored left to right, with the angle
    maps following the grasps.

    A quarter turn adds ±90° to every grasp axis, so 2θ moves by 180° and cos and sin both
    change sign; a mirror sends θ to −θ, so sin changes sign.
    """
    inputs, targets = inputs.rot90(turns, (2, 3)), targets.rot90(turns, (2, 3))
    sign = torch.ones(len(MAPS))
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


def train_network(
    inputs: np.ndarray, targets: np.ndarray, params: NetParams = NetParams()
) -> tuple[GraspNet, list[float]]:
    """Train a GraspNet on images and targets with GR-ConvNet's loss (smooth L1 per map).

    Parameters
    ----------
    inputs : (n, h, w) float32, ``network_input`` images
    targets : (n, 4, h, w) float32, ``target_array`` maps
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
            loss = functional.smooth_l1_loss(net(x), y)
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


def top_grasp(maps: np.ndarray, params: NetParams, jaw_px: float, blur: float = 1.0):
    """The best grasp of one image's predicted maps, as GR-ConvNet picks it.

    The quality map is smoothed with a Gaussian of ``blur`` pixels (GR-ConvNet uses 2 on
    300 px images) and its maximum is the centre; the angle is half the angle of the
    (cos, sin) pair there and the width is read back in pixels.

    Returns
    -------
    grasp : PlanarGrasps with one grasp (jaw ``jaw_px``) and its quality
    """
    quality = gaussian_filter(maps[0], blur)
    v, u = np.unravel_index(int(np.argmax(quality)), quality.shape)
    angle = 0.5 * math.atan2(float(maps[2, v, u]), float(maps[1, v, u]))
    width = max(float(maps[3, v, u]) * params.width_scale, 1.0)
    return PlanarGrasps.from_arrays(
        [u], [v], [angle], [width], [jaw_px], quality=[float(np.clip(quality[v, u], 0, 1))]
    )
