"""BatchNorm folding before export: inference graphs carry no BatchNormalization node.

Every ``Conv2d -> BatchNorm2d`` pair (the conv's output used only by the BN) becomes one conv
with the BN's scale and shift folded into its weights and bias: FCN-R-nL, DenseNet's stems and
its dense layers' second BN. A BN that follows no conv (DenseNet's pre-activation ``norm1`` /
transition / ``norm5`` and VPG's head ``norm0``, which read concatenated features through a
ReLU-free path no conv owns) becomes an explicit per-channel affine ``x * scale + shift``, the
exact eval-mode BN, so the exported graph is still BN-free. Folding happens in torch on a copy
(``torch.fx`` trace), so the caller's model is untouched.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Tuple

import torch
from torch import fx, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


class ChannelAffine(nn.Module):
    """Per-channel ``x * scale + shift``: an eval-mode BatchNorm2d with no conv to fold into."""

    def __init__(self, bn: nn.BatchNorm2d) -> None:
        super().__init__()
        var = bn.running_var.detach().double()
        mean = bn.running_mean.detach().double()
        gamma = bn.weight.detach().double() if bn.weight is not None else torch.ones_like(var)
        beta = bn.bias.detach().double() if bn.bias is not None else torch.zeros_like(var)
        scale = gamma / torch.sqrt(var + bn.eps)
        shift = beta - mean * scale
        self.register_buffer("scale", scale.float().view(1, -1, 1, 1))
        self.register_buffer("shift", shift.float().view(1, -1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.shift


@dataclass(frozen=True)
class FoldReport:
    folded: int  # BatchNorm2d folded into the conv before it
    affine: int  # BatchNorm2d turned into ChannelAffine (no conv before it)


def fold_batchnorm(model: nn.Module) -> Tuple[nn.Module, FoldReport]:
    """An eval-mode copy of ``model`` without BatchNorm2d modules, and what was done."""
    model = copy.deepcopy(model).eval()
    gm = fx.symbolic_trace(model)
    modules = dict(gm.named_modules())
    folded = affine = 0
    for node in list(gm.graph.nodes):
        if node.op != "call_module" or not isinstance(modules.get(node.target), nn.BatchNorm2d):
            continue
        bn = modules[node.target]
        prev = node.args[0]
        conv = modules.get(prev.target) if isinstance(prev, fx.Node) and prev.op == "call_module" else None
        if isinstance(conv, nn.Conv2d) and len(prev.users) == 1 and bn.track_running_stats:
            gm.set_submodule(prev.target, fuse_conv_bn_eval(conv, bn))
            node.replace_all_uses_with(prev)
            gm.graph.erase_node(node)
            folded += 1
        else:
            gm.set_submodule(node.target, ChannelAffine(bn))
            affine += 1
    gm.graph.lint()
    gm.delete_all_unused_submodules()
    gm.recompile()
    return gm.eval(), FoldReport(folded, affine)
