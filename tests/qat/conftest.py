"""A tiny FCN-shaped network (ConvBN blocks + 1x1 head), its spec and block scenes, for QAT tests."""

from __future__ import annotations

from collections import OrderedDict
from typing import List, Tuple

import numpy as np
import pytest
import torch
from torch import nn

from edgeq.data import SynthSource
from edgeq.models.fcn import ConvBN
from edgeq.runtime.spec import ModelSpec


class TinyFCN(nn.Module):
    """80 -> 40 -> 20: the FCN layout (ConvBN blocks, 1x1 head with bias) with few channels."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.features = nn.Sequential(
            OrderedDict(
                b1=ConvBN(4, 8, 3, 2),
                b2=ConvBN(8, 8, 3, 2),
                b3=ConvBN(8, 16, 3, 1),
            )
        )
        self.head = nn.Conv2d(16, 2, 1, bias=True)
        with torch.no_grad():  # trained-looking BatchNorm statistics, a head with real range
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.running_mean.uniform_(-0.3, 0.3)
                    m.running_var.uniform_(0.5, 2.0)
                    m.weight.uniform_(0.5, 1.5)
                    m.bias.uniform_(-0.2, 0.2)
            self.head.weight.normal_(0.0, 0.3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


@pytest.fixture(scope="session")
def tiny_spec() -> ModelSpec:
    return ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))


@pytest.fixture
def tiny_fcn() -> TinyFCN:
    return TinyFCN().eval()


@pytest.fixture(scope="session")
def tiny_scenes(tiny_spec: ModelSpec) -> List[Tuple[np.ndarray, np.ndarray]]:
    src = SynthSource(4, seed=3, size=tiny_spec.heightmap_size)
    return [src[i] for i in range(len(src))]
