"""Fake quantization (torch's kernels): the uniform affine formula and the STE gradient by hand, observers."""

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


def test_minmax_observer_calibrates_then_quantizes() -> None:
    q = ActivationQuantizer("int8", observer="minmax")
    x = torch.linspace(-2.0, 1.0, 101)
    assert torch.equal(q(x), x)  # observing: pass-through
    q.finish_observing()
    assert float(q.lo) == -2.0 and float(q.hi) == 1.0
    scale, zero = q.qparams()
    assert scale == pytest.approx(2.0 / 127) and zero == 0
    y = q(torch.tensor([0.3, 5.0]))
    assert torch.allclose(y, torch.tensor([round(0.3 / scale) * scale, 127 * scale]))
    fresh = ActivationQuantizer("uint8")
    with pytest.raises(EdgeqError, match="never calibrated"):
        fresh.finish_observing()


def test_percentile_observer_ignores_an_outlier_by_hand() -> None:
    # 10000 values 0, 1/9999, ..., 1 and one 1000: n = 10001, the 99.99 % quantile is the
    # round(10001 * 0.9999) = 10000th smallest value (1.0), the 0.01 % one the 2nd (1/9999)
    q = ActivationQuantizer("uint8", observer="percentile")
    q(torch.cat([torch.arange(10000) / 9999.0, torch.tensor([1000.0])]))
    q.finish_observing()
    assert float(q.hi) == pytest.approx(1.0) and float(q.lo) == pytest.approx(1 / 9999)
    scale, zero = q.qparams()  # the range widened to include 0: [0, 1] on 255 steps
    assert scale == pytest.approx(1 / 255) and zero == 0
    assert float(q(torch.tensor([1000.0]))) == pytest.approx(1.0)  # the outlier saturates


def test_histogram_observer_gives_a_symmetric_range_inside_the_data() -> None:
    torch.manual_seed(0)
    q = ActivationQuantizer("int8", observer="histogram")
    xs = [torch.randn(20000) ** 3 for _ in range(3)]  # heavy tails
    for x in xs:
        q(x)
    q.finish_observing()
    a = torch.cat(xs).abs()
    assert float(a.quantile(0.99)) < float(q.hi) <= float(a.max()) * 1.01
    assert float(q.lo) == pytest.approx(-float(q.hi), rel=0.02)  # int8: symmetric
