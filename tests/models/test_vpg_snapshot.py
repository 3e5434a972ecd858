"""A VPG snapshot as VPG wrote it loads into edgeq's VPG net and computes VPG's function.

The state dict is built here from the architecture alone, with the key names of VPG's era
(PyTorch 0.3, torchvision < 0.3: dense layers ``norm.1``, ``conv.1``, ``norm.2``, ``conv.2``; no
``num_batches_tracked``), never from edgeq's model; the expected output is a functional forward
of DenseNet-121 and VPG's heads written here with ``torch.nn.functional`` from those keys.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List

import torch
import torch.nn.functional as F

from edgeq.models import checkpoint

GROWTH, BLOCKS, INIT, BN_SIZE = 32, (6, 12, 24, 16), 64, 4  # DenseNet-121
TRUNKS = ("push_color_trunk", "push_depth_trunk", "grasp_color_trunk", "grasp_depth_trunk")


def _bn(sd: Dict[str, torch.Tensor], key: str, c: int, g: torch.Generator) -> None:
    sd[f"{key}.weight"] = torch.rand(c, generator=g) + 0.5
    sd[f"{key}.bias"] = torch.randn(c, generator=g) * 0.1
    sd[f"{key}.running_mean"] = torch.randn(c, generator=g) * 0.1
    sd[f"{key}.running_var"] = torch.rand(c, generator=g) + 0.5


def _conv(sd: Dict[str, torch.Tensor], key: str, cout: int, cin: int, k: int, g: torch.Generator) -> None:
    sd[f"{key}.weight"] = torch.randn(cout, cin, k, k, generator=g) * (2.0 / (cin * k * k)) ** 0.5


def vpg_snapshot(seed: int = 0) -> Dict[str, torch.Tensor]:
    """VPG's reinforcement_net state dict with torchvision 0.2 DenseNet-121 key names."""
    g = torch.Generator().manual_seed(seed)
    sd: Dict[str, torch.Tensor] = {}
    for trunk in TRUNKS:
        f = f"{trunk}.features"
        _conv(sd, f"{f}.conv0", INIT, 3, 7, g)
        _bn(sd, f"{f}.norm0", INIT, g)
        c = INIT
        for b, layers in enumerate(BLOCKS, 1):
            for i in range(1, layers + 1):
                p = f"{f}.denseblock{b}.denselayer{i}"
                _bn(sd, f"{p}.norm.1", c, g)
                _conv(sd, f"{p}.conv.1", BN_SIZE * GROWTH, c, 1, g)
                _bn(sd, f"{p}.norm.2", BN_SIZE * GROWTH, g)
                _conv(sd, f"{p}.conv.2", GROWTH, BN_SIZE * GROWTH, 3, g)
                c += GROWTH
            if b < len(BLOCKS):
                _bn(sd, f"{f}.transition{b}.norm", c, g)
                _conv(sd, f"{f}.transition{b}.conv", c // 2, c, 1, g)
                c //= 2
        _bn(sd, f"{f}.norm5", c, g)
        sd[f"{trunk}.classifier.weight"] = torch.randn(1000, c, generator=g) * 0.01
        sd[f"{trunk}.classifier.bias"] = torch.zeros(1000)
    for net in ("push", "grasp"):
        _bn(sd, f"{net}net.{net}-norm0", 2048, g)
        _conv(sd, f"{net}net.{net}-conv0", 64, 2048, 1, g)
        _bn(sd, f"{net}net.{net}-norm1", 64, g)
        _conv(sd, f"{net}net.{net}-conv1", 1, 64, 1, g)
    return sd


def _bn_relu(x: torch.Tensor, sd: Dict[str, torch.Tensor], key: str) -> torch.Tensor:
    y = F.batch_norm(
        x,
        sd[f"{key}.running_mean"],
        sd[f"{key}.running_var"],
        sd[f"{key}.weight"],
        sd[f"{key}.bias"],
        training=False,
        eps=1e-5,
    )
    return F.relu(y)


def _trunk(x: torch.Tensor, sd: Dict[str, torch.Tensor], trunk: str) -> torch.Tensor:
    f = f"{trunk}.features"
    x = F.conv2d(x, sd[f"{f}.conv0.weight"], stride=2, padding=3)
    x = F.max_pool2d(_bn_relu(x, sd, f"{f}.norm0"), 3, stride=2, padding=1)
    for b, layers in enumerate(BLOCKS, 1):
        feats: List[torch.Tensor] = [x]
        for i in range(1, layers + 1):
            p = f"{f}.denseblock{b}.denselayer{i}"
            y = F.conv2d(_bn_relu(torch.cat(feats, 1), sd, f"{p}.norm.1"), sd[f"{p}.conv.1.weight"])
            feats.append(F.conv2d(_bn_relu(y, sd, f"{p}.norm.2"), sd[f"{p}.conv.2.weight"], padding=1))
        x = torch.cat(feats, 1)
        if b < len(BLOCKS):
            x = F.avg_pool2d(
                F.conv2d(_bn_relu(x, sd, f"{f}.transition{b}.norm"), sd[f"{f}.transition{b}.conv.weight"]), 2
            )
    key = f"{f}.norm5"  # VPG's features end at norm5: batch norm, no ReLU
    return F.batch_norm(
        x,
        sd[f"{key}.running_mean"],
        sd[f"{key}.running_var"],
        sd[f"{key}.weight"],
        sd[f"{key}.bias"],
        training=False,
        eps=1e-5,
    )


def vpg_forward(sd: Dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """(N, 4, R, R) normalised RGB-D -> (N, 2, R/32, R/32): VPG's push and grasp Q maps."""
    color, depth = x[:, :3], x[:, 3:4].expand(-1, 3, -1, -1)  # VPG feeds depth as 3 channels
    out: List[torch.Tensor] = []
    for net in ("push", "grasp"):
        h = torch.cat((_trunk(color, sd, f"{net}_color_trunk"), _trunk(depth, sd, f"{net}_depth_trunk")), 1)
        h = F.conv2d(_bn_relu(h, sd, f"{net}net.{net}-norm0"), sd[f"{net}net.{net}-conv0.weight"])
        out.append(F.conv2d(_bn_relu(h, sd, f"{net}net.{net}-norm1"), sd[f"{net}net.{net}-conv1.weight"]))
    return torch.cat(out, 1)


def test_vpg_era_snapshot_loads_strict_and_computes_vpgs_function(tmp_path: Path) -> None:
    snap = vpg_snapshot()
    assert "push_color_trunk.features.denseblock1.denselayer1.norm.1.weight" in snap
    assert not any(k.endswith("num_batches_tracked") for k in snap)
    torch.save(snap, tmp_path / "snapshot-backup.reinforcement.pth")
    ckpt = checkpoint.load(tmp_path / "snapshot-backup.reinforcement.pth")
    assert ckpt.arch == "vpg" and ckpt.spec.input_size == 640
    model = ckpt.build_model()  # strict=True: every VPG key found, none missing
    upgraded = {k for k in model.state_dict() if not k.endswith("num_batches_tracked")}
    assert len(upgraded) == len(snap)
    # DenseNet runs at any multiple of 32: 64 x 64 checks the function at 1/100 of VPG's cost
    x = torch.randn(1, 4, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got, want = model(x), vpg_forward(snap, x)
    assert got.shape == want.shape == (1, 2, 2, 2)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
