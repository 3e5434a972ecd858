"""The paper's fully convolutional Q-networks, FCN-R-nL (Ferraro et al. 2022, Table 1).

Five layers ConvBN1..5 with 16, 32, 64, 128, 256 channels; each layer is two ConvBN blocks
(Conv2d without bias, BatchNorm2d, ReLU; padding k//2). ConvBN1-3 use 5x5 kernels, ConvBN4-5 3x3.
4L drops ConvBN1, 3L drops ConvBN1 and ConvBN2. The first conv of each layer strides by 2, starting
from the first layer present, until the map is 20 x 20; later layers use stride 1. Head: one 1x1
conv 256 -> 2 (push, grasp) with bias.

``width_divisor`` d makes a narrow variant of the same geometry (a draft that proposes for a
policy, docs/design.md §6): every layer has 16/d, 32/d, 64/d, 128/d, 256/d channels and the head
maps the last layer's 256/d channels to 2; kernels, strides, input and output sizes are the same.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import List, Tuple

import torch
from torch import nn

from ..errors import EdgeqError

LAYER_CHANNELS = (16, 32, 64, 128, 256)
LAYER_KERNELS = (5, 5, 5, 3, 3)
OUTPUT_SIZE = 20


class ConvBN(nn.Sequential):
    """Conv2d (no bias) -> BatchNorm2d -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int) -> None:
        super().__init__(
            OrderedDict(
                conv=nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
                bn=nn.BatchNorm2d(cout),
                relu=nn.ReLU(inplace=True),
            )
        )


#: width divisors with whole channel counts in every layer (16 / d)
WIDTH_DIVISORS = (1, 2, 4, 8, 16)


def layer_channels(width_divisor: int = 1) -> Tuple[int, ...]:
    """The five layers' channels at ``width_divisor`` (1: the paper's 16, 32, 64, 128, 256)."""
    if isinstance(width_divisor, bool) or width_divisor not in WIDTH_DIVISORS:
        raise EdgeqError(
            f"width_divisor {width_divisor!r} is not supported; valid: "
            f"{', '.join(str(d) for d in WIDTH_DIVISORS)}"
        )
    return tuple(c // width_divisor for c in LAYER_CHANNELS)


def layer_plan(input_size: int, num_layers: int, width_divisor: int = 1) -> List[Tuple[int, int, int, int]]:
    """(layer index 1..5, in channels, out channels, stride of the first conv) per layer."""
    if num_layers not in (3, 4, 5):
        raise EdgeqError(f"num_layers {num_layers} is not supported; valid: 3, 4, 5")
    channels = layer_channels(width_divisor)
    first = 5 - num_layers  # index into LAYER_CHANNELS of the first layer present
    size, cin, plan = input_size, 4, []
    for i in range(first, 5):
        stride = 2 if size > OUTPUT_SIZE else 1
        if stride == 2:
            size = (size + 1) // 2
        plan.append((i + 1, cin, channels[i], stride))
        cin = channels[i]
    if size != OUTPUT_SIZE:
        raise EdgeqError(
            f"input size {input_size} with {num_layers} layers gives a {size}x{size} map, "
            f"not {OUTPUT_SIZE}x{OUTPUT_SIZE}; valid input sizes: 20 * 2**k with k <= {num_layers}"
        )
    return plan


class FCN(nn.Module):
    """FCN-R-nL: (N, 4, R, R) normalised RGB-D -> (N, 2, 20, 20) Q values (push, grasp);
    ``width_divisor`` divides every layer's channels (a narrow draft of the same geometry)."""

    def __init__(self, input_size: int = 160, num_layers: int = 4, width_divisor: int = 1) -> None:
        super().__init__()
        self.input_size = input_size
        self.num_layers = num_layers
        self.width_divisor = width_divisor
        layers = OrderedDict()
        for idx, cin, cout, stride in layer_plan(input_size, num_layers, width_divisor):
            k = LAYER_KERNELS[idx - 1]
            layers[f"convbn{idx}"] = nn.Sequential(
                OrderedDict(
                    block1=ConvBN(cin, cout, k, stride),
                    block2=ConvBN(cout, cout, k, 1),
                )
            )
        self.features = nn.Sequential(layers)
        self.head = nn.Conv2d(layer_channels(width_divisor)[-1], 2, kernel_size=1, bias=True)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.head.weight, std=0.01)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))
