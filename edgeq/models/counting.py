"""Parameter and multiply-accumulate counts, by the convention of torchinfo (and the paper).

Conv: weight elements x output pixels (+ bias elements x output pixels); Linear: weight + bias
elements per sample; BatchNorm: 2*C per image (its affine weight and bias, once per image, as
torchinfo counts any other parametrised layer); ReLU, pooling, upsampling, concatenation: 0.
Counted per image with forward hooks on one dummy input, so only modules that actually run are
counted (VPG's unused ImageNet classifiers contribute parameters but no MACs). The forward runs
on a copy of the model on PyTorch's "meta" device: shapes only, no arithmetic, so counting the
1.5 TMAC VPG network takes milliseconds.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import List

import torch
from torch import nn


@dataclass(frozen=True)
class Counts:
    params: int  # all parameters of the module, used or not
    params_used: int  # parameters of modules that run in forward
    macs: int  # per image (batch 1)


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count(model: nn.Module, input_size: int, in_channels: int = 4) -> Counts:
    """Count params and per-image MACs of ``model`` on a (1, C, R, R) input."""
    macs: List[int] = []
    used: List[int] = []
    seen = set()

    def hook(mod: nn.Module, _inp: object, out: torch.Tensor) -> None:
        own = [p for p in mod.parameters(recurse=False)]
        if id(mod) not in seen:
            seen.add(id(mod))
            used.append(sum(p.numel() for p in own))
        if isinstance(mod, nn.modules.conv._ConvNd):
            pixels = int(out[0, 0].numel())
            n = mod.weight.numel() + (mod.bias.numel() if mod.bias is not None else 0)
            macs.append(n * pixels)
        elif own:  # BatchNorm, Linear, ...: parameter elements once per sample
            macs.append(sum(p.numel() for p in own))

    meta = copy.deepcopy(model).to("meta").eval()
    leaves = [m for m in meta.modules() if not list(m.children())]
    handles = [m.register_forward_hook(hook) for m in leaves]
    try:
        with torch.no_grad():
            meta(torch.zeros(1, in_channels, input_size, input_size, device="meta"))
    finally:
        for h in handles:
            h.remove()
    return Counts(params=count_params(model), params_used=sum(used), macs=sum(macs))
