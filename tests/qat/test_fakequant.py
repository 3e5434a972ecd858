"""Fake quantization: the uniform affine formula (hand-worked numbers) and the STE gradient."""

from __future__ import annotations

import pytest
import torch

from edgeq.errors import EdgeqError
from edgeq.qat.fakequant import (
    ActivationQuantizer,
    affine_qparams,
    fake_quantize,
    quantize_weight,
    weight_scales,
)


def test_forward_matches_uniform_affine_formula_by_hand() -> None:
    # s = 0.5, z = 10, uint8: x_int = clamp(round(x/s) + z, 0, 255), x_hat = s (x_int - z)
    x = torch.tensor([-6.0, -1.26, 0.0, 0.74, 3.3, 130.0, 1.25, 1.75])
    # x/s: -12, -2.52, 0, 1.48, 6.6, 260, 2.5, 3.5 -> round (half to even): -12, -3, 0, 1, 7, 260, 2, 4
    # + z: -2, 7, 10, 11, 17, 270, 12, 14 -> clamp: 0, 7, 10, 11, 17, 255, 12, 14
    expected = torch.tensor([-5.0, -1.5, 0.0, 0.5, 3.5, 122.5, 1.0, 2.0])
    y = fake_quantize(x, torch.tensor(0.5), torch.tensor(10.0), 0, 255)
    assert torch.equal(y, expected)


def test_ste_gradient_is_one_inside_the_clamp_range_and_zero_outside() -> None:
    x = torch.tensor([-6.0, -1.26, 0.0, 0.74, 3.3, 130.0, 1.25, 1.75], requires_grad=True)
    y = fake_quantize(x, torch.tensor(0.5), torch.tensor(10.0), 0, 255)
    y.backward(torch.full_like(x, 3.0))
    # pre-clamp codes -2 and 270 are outside [0, 255]
    assert torch.equal(x.grad, torch.tensor([0.0, 3, 3, 3, 3, 0, 3, 3]))


def test_matches_torch_builtin_fake_quantize_forward_and_gradient() -> None:
    torch.manual_seed(0)
    x = (torch.randn(2000) * 3).requires_grad_(True)
    x_ref = x.detach().clone().requires_grad_(True)
    y = fake_quantize(x, torch.tensor(0.02), torch.tensor(-3.0), -128, 127)
    y_ref = torch.fake_quantize_per_tensor_affine(x_ref, 0.02, -3, -128, 127)
    assert torch.allclose(y, y_ref, atol=1e-6)
    g = torch.randn(2000)
    y.backward(g)
    y_ref.backward(g)
    assert torch.equal(x.grad, x_ref.grad)
    assert 0 < int((x.grad == 0).sum()) < 2000  # both regimes present


def test_affine_qparams_by_hand() -> None:
    s, z = affine_qparams(-1.0, 3.0, "uint8")  # s = 4/255, z = round(0 + 1 / s) = round(63.75)
    assert s == pytest.approx(4 / 255) and z == 64
    s, z = affine_qparams(-1.0, 3.0, "int8")  # symmetric: max(|lo|, hi) / 127
    assert s == pytest.approx(3 / 127) and z == 0
    s, z = affine_qparams(0.5, 2.0, "uint8")  # range widened to include 0
    assert s == pytest.approx(2 / 255) and z == 0
    with pytest.raises(EdgeqError, match="int4"):
        affine_qparams(0, 1, "int4")


def test_weight_quantization_is_per_channel_symmetric() -> None:
    w = torch.tensor([[1.27, -0.5, 0.013], [-0.254, 0.1, 0.0]]).reshape(2, 3, 1, 1)
    assert torch.allclose(weight_scales(w).flatten(), torch.tensor([0.01, 0.002]))
    q = quantize_weight(w).reshape(2, 3)
    # 0.013 / 0.01 = 1.3 -> 1 -> 0.01; -0.5 -> -50 -> -0.5; 0.1 / 0.002 = 50
    assert torch.allclose(q, torch.tensor([[1.27, -0.5, 0.01], [-0.254, 0.1, 0.0]]), atol=1e-7)


def test_activation_observer_calibrates_then_quantizes() -> None:
    q = ActivationQuantizer("int8")
    x = torch.linspace(-2.0, 1.0, 101)
    assert torch.equal(q(x), x)  # observing: pass-through
    q.observing = False
    assert float(q.lo) == -2.0 and float(q.hi) == 1.0
    scale, zero = q.qparams()
    assert scale == pytest.approx(2.0 / 127) and zero == 0
    y = q(torch.tensor([0.3, 5.0]))
    assert torch.allclose(y, torch.tensor([round(0.3 / scale) * scale, 127 * scale]))
    fresh = ActivationQuantizer("uint8")
    fresh.observing = False
    with pytest.raises(EdgeqError, match="never calibrated"):
        fresh(x)
