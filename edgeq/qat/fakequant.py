"""Fake quantization with the straight-through estimator (DESIGN.md section 6).

Uniform affine quantization: ``x_int = clamp(round(x / s) + z, qmin, qmax)``, ``x_hat = s (x_int - z)``.
The forward pass returns ``x_hat`` (still float, so training continues in float); the backward
pass lets the gradient through rounding unchanged where ``round(x / s) + z`` falls inside
``[qmin, qmax]`` and blocks it (0) where the clamp saturates: the straight-through estimator.
``round`` is half-to-even, as ONNX ``QuantizeLinear`` and TensorRT round, so the exported QDQ
model computes the same numbers.

Weights: per-output-channel symmetric int8 in ``[-127, 127]`` (``s_c = max|W_c| / 127``,
``z = 0``). Activations: per-tensor, either symmetric int8 (``z = 0``, ``[-128, 127]``: what
TensorRT's explicit mode accepts) or affine uint8 (``[0, 255]``, ONNX Runtime / OpenVINO only).
Activation ranges come from an observer: calibrated first on real inputs, then frozen, or
tracked by an exponential moving average during fine-tuning.
"""

from __future__ import annotations

from typing import Any, Tuple

import torch
from torch import nn

from ..errors import EdgeqError, choice_error

ACT_DTYPES = {"int8": (-128, 127), "uint8": (0, 255)}
WEIGHT_RANGE = (-127, 127)
OBSERVERS = ("freeze", "ema")
EPS = 1e-8


class FakeQuantSTE(torch.autograd.Function):
    """``s * (clamp(round(x/s) + z, qmin, qmax) - z)`` with the straight-through gradient."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor, qmin: int, qmax: int) -> torch.Tensor:
        q = torch.round(x / scale) + zero_point
        inside = (q >= qmin) & (q <= qmax)
        ctx.save_for_backward(inside)
        return (torch.clamp(q, qmin, qmax) - zero_point) * scale

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> Tuple[Any, ...]:
        (inside,) = ctx.saved_tensors
        return grad * inside.to(grad.dtype), None, None, None, None


def fake_quantize(x: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor, qmin: int, qmax: int) -> torch.Tensor:
    """Fake-quantize ``x``; ``scale`` / ``zero_point`` broadcast against it (per tensor or channel)."""
    return FakeQuantSTE.apply(x, scale, zero_point, qmin, qmax)


def affine_qparams(lo: float, hi: float, dtype: str) -> Tuple[float, int]:
    """(scale, zero point) covering ``[lo, hi]`` (widened to include 0) for ``dtype``."""
    if dtype not in ACT_DTYPES:
        raise choice_error("activation dtype", dtype, list(ACT_DTYPES))
    qmin, qmax = ACT_DTYPES[dtype]
    lo, hi = min(float(lo), 0.0), max(float(hi), 0.0)
    if dtype == "int8":  # symmetric: z = 0
        return max(max(-lo, hi) / qmax, EPS), 0
    scale = max((hi - lo) / (qmax - qmin), EPS)
    zero = int(min(max(round(qmin - lo / scale), qmin), qmax))
    return scale, zero


def weight_scales(weight: torch.Tensor) -> torch.Tensor:
    """Per-output-channel symmetric scales ``max|W_c| / 127``, shaped to broadcast over ``weight``."""
    amax = weight.detach().abs().reshape(weight.shape[0], -1).amax(dim=1).clamp_min(EPS * WEIGHT_RANGE[1])
    return (amax / WEIGHT_RANGE[1]).reshape(-1, *([1] * (weight.dim() - 1)))


def quantize_weight(weight: torch.Tensor) -> torch.Tensor:
    """Per-channel symmetric int8 fake quantization of a conv weight (STE gradient)."""
    scale = weight_scales(weight)
    return fake_quantize(weight, scale, torch.zeros_like(scale), *WEIGHT_RANGE)


class ActivationQuantizer(nn.Module):
    """Per-tensor activation fake-quant with a min/max observer.

    States: ``observing`` (record min/max, pass the input through), then quantizing with the
    range either frozen (``observer="freeze"``) or updated by an EMA with ``momentum``
    (``observer="ema"``) on every training forward.
    """

    def __init__(self, dtype: str = "int8", observer: str = "freeze", momentum: float = 0.01) -> None:
        super().__init__()
        if dtype not in ACT_DTYPES:
            raise choice_error("activation dtype", dtype, list(ACT_DTYPES))
        if observer not in OBSERVERS:
            raise choice_error("observer", observer, list(OBSERVERS))
        self.dtype = dtype
        self.observer = observer
        self.momentum = float(momentum)
        self.observing = True
        self.register_buffer("lo", torch.tensor(float("inf")))
        self.register_buffer("hi", torch.tensor(float("-inf")))

    @property
    def calibrated(self) -> bool:
        return bool(torch.isfinite(self.lo) and torch.isfinite(self.hi))

    def qparams(self) -> Tuple[float, int]:
        if not self.calibrated:
            raise EdgeqError("activation quantizer was never calibrated; run calibrate() on real inputs first")
        return affine_qparams(float(self.lo), float(self.hi), self.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.observing:
            with torch.no_grad():
                self.lo.copy_(torch.minimum(self.lo, x.min()))
                self.hi.copy_(torch.maximum(self.hi, x.max()))
            return x
        if self.observer == "ema" and self.training:
            with torch.no_grad():
                m = self.momentum
                self.lo.mul_(1 - m).add_(m * x.min())
                self.hi.mul_(1 - m).add_(m * x.max())
        scale, zero = self.qparams()
        qmin, qmax = ACT_DTYPES[self.dtype]
        return fake_quantize(x, x.new_tensor(scale), x.new_tensor(float(zero)), qmin, qmax)

    def extra_repr(self) -> str:
        return f"dtype={self.dtype}, observer={self.observer}, range=[{float(self.lo):.4g}, {float(self.hi):.4g}]"
