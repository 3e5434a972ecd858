"""VPG's baseline Q-network ("reinforcement_net", Zeng et al. 2018) with VPG's own names.

A push net and a grasp net, each with two DenseNet-121 trunks (RGB, and depth copied to three
channels) -> concat 2048 ch at 20x20 -> BN, ReLU, 1x1 conv 2048->64, BN, ReLU, 1x1 conv 64->1
(no biases). Attribute and module names are VPG's, so VPG snapshot files load with strict=True.

edgeq contract: (N, 4, 640, 640) normalised RGB-D in, (N, 2, 20, 20) out (push, grasp). VPG
rotated the trunk features back before the head; edgeq rotates the outputs back after the net
(the heads are 1x1, so this only differs where the inverse rotation samples outside the map,
which is outside the heightmap crop).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from typing import Dict

import torch
from torch import nn

from .densenet import densenet121


def _head(prefix: str) -> nn.Sequential:
    return nn.Sequential(
        OrderedDict(
            [
                (f"{prefix}-norm0", nn.BatchNorm2d(2048)),
                (f"{prefix}-relu0", nn.ReLU(inplace=True)),
                (f"{prefix}-conv0", nn.Conv2d(2048, 64, kernel_size=1, stride=1, bias=False)),
                (f"{prefix}-norm1", nn.BatchNorm2d(64)),
                (f"{prefix}-relu1", nn.ReLU(inplace=True)),
                (f"{prefix}-conv1", nn.Conv2d(64, 1, kernel_size=1, stride=1, bias=False)),
            ]
        )
    )


class VPGNet(nn.Module):
    """VPG reinforcement_net: four DenseNet-121 trunks and two 1x1 heads."""

    def __init__(self) -> None:
        super().__init__()
        self.push_color_trunk = densenet121()
        self.push_depth_trunk = densenet121()
        self.grasp_color_trunk = densenet121()
        self.grasp_depth_trunk = densenet121()
        self.pushnet = _head("push")
        self.graspnet = _head("grasp")
        for name, m in self.named_modules():  # VPG's head initialisation
            if "push-" in name or "grasp-" in name:
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight)
                elif isinstance(m, nn.BatchNorm2d):
                    nn.init.ones_(m.weight)
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        color = x[:, :3]
        depth = x[:, 3:4].expand(-1, 3, -1, -1)
        push = torch.cat((self.push_color_trunk.features(color), self.push_depth_trunk.features(depth)), 1)
        grasp = torch.cat((self.grasp_color_trunk.features(color), self.grasp_depth_trunk.features(depth)), 1)
        return torch.cat((self.pushnet(push), self.graspnet(grasp)), 1)


# torchvision < 0.3 (VPG's era) named dense-layer modules "norm.1", "conv.2", ...
_OLD_DENSE_KEY = re.compile(
    r"^(.*denselayer\d+\.(?:norm|relu|conv))\.((?:[12])\.(?:weight|bias|running_mean|running_var))$"
)

VPG_KEY_PREFIXES = (
    "push_color_trunk.",
    "push_depth_trunk.",
    "grasp_color_trunk.",
    "grasp_depth_trunk.",
    "pushnet.",
    "graspnet.",
)


def upgrade_vpg_state_dict(state: Dict[str, torch.Tensor]) -> OrderedDict[str, torch.Tensor]:
    """Rename old torchvision dense-layer keys ("norm.1" -> "norm1"); other keys unchanged."""
    out: OrderedDict[str, torch.Tensor] = OrderedDict()
    for key, value in state.items():
        m = _OLD_DENSE_KEY.match(key)
        out[m.group(1) + m.group(2) if m else key] = value
    return out


def looks_like_vpg_state_dict(state: object) -> bool:
    """True for a bare VPG snapshot: a flat tensor dict whose keys are VPG's."""
    if not isinstance(state, dict) or not state:
        return False
    keys = [k for k in state if isinstance(k, str)]
    if len(keys) != len(state):
        return False
    return all(k.startswith(VPG_KEY_PREFIXES) for k in keys) and any(
        k.startswith("pushnet.push-conv1") for k in keys
    )
