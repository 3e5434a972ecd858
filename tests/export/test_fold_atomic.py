"""BatchNorm folding is exact; a failed or interrupted export leaves the previous file intact."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest
import torch
from torch import nn

from edgeq.errors import EdgeqError
from edgeq.export import export_onnx, fold_batchnorm
from edgeq.models import create_model
from edgeq.models.checkpoint import init_checkpoint
from edgeq.models.densenet import _DenseBlock, _Transition


def _randomize_bn(model: nn.Module) -> None:
    g = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g))
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=g))
            m.bias.data.copy_(torch.randn(m.num_features, generator=g))


def test_fold_fcn_is_exact_and_bn_free() -> None:
    model = create_model("fcn-80-4l").eval()
    _randomize_bn(model)
    folded, report = fold_batchnorm(model)
    assert report.folded == 8 and report.affine == 0
    assert not [m for m in folded.modules() if isinstance(m, nn.BatchNorm2d)]
    x = torch.randn(2, 4, 80, 80)
    with torch.no_grad():
        ref, got = model(x), folded(x)
    assert (got - ref).abs().max() <= 1e-5 * ref.abs().max()
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())  # the original is untouched


def test_fold_densenet_pre_activation_bn_becomes_affine() -> None:
    net = nn.Sequential(
        nn.Conv2d(3, 8, 3, padding=1, bias=False),
        nn.BatchNorm2d(8),
        nn.ReLU(),
        _DenseBlock(2, 8, bn_size=2, growth_rate=4),
        _Transition(16, 8),
    ).eval()
    _randomize_bn(net)
    folded, report = fold_batchnorm(net)
    # stem BN and each dense layer's norm2 follow a conv; norm1 (x2) and the transition's norm do not
    assert report.folded == 3 and report.affine == 3
    x = torch.randn(2, 3, 16, 16)
    with torch.no_grad():
        ref, got = net(x), folded(x)
    assert (got - ref).abs().max() <= 1e-5 * ref.abs().max()


def test_interrupted_write_keeps_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ckpt = init_checkpoint(tmp_path / "m.pt", "fcn-80-3l")
    dest = tmp_path / "m.onnx"
    dest.write_bytes(b"previous artifact")
    real_save = onnx.save

    def save_then_die(proto, path, *a, **k):
        real_save(proto, path, *a, **k)
        with open(path, "r+b") as f:  # half-written file, then the process "dies"
            f.truncate(1000)
        raise KeyboardInterrupt

    monkeypatch.setattr(onnx, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        export_onnx(ckpt, dest)
    assert dest.read_bytes() == b"previous artifact"
    assert [p.name for p in tmp_path.iterdir()] == sorted(["m.pt", "m.onnx"]) or set(
        p.name for p in tmp_path.iterdir()
    ) == {"m.pt", "m.onnx"}


def test_parity_failure_writes_nothing(tmp_path: Path) -> None:
    ckpt = init_checkpoint(tmp_path / "m.pt", "fcn-80-3l")
    with pytest.raises(EdgeqError, match="FAILED"):
        export_onnx(ckpt, tmp_path / "m.onnx", tolerance=-1.0)  # no error is <= -1
    assert set(p.name for p in tmp_path.iterdir()) == {"m.pt"}
