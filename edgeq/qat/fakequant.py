"""Fake quantization through torch's own kernels, with calibrated activation ranges (docs/design.md §6).

Uniform affine quantization: ``x_int = clamp(round(x / s) + z, qmin, qmax)``, ``x_hat = s (x_int - z)``.
The forward pass returns ``x_hat`` (still float, so training continues in float); the gradient
is the straight-through estimator (1 where ``round(x / s) + z`` falls inside ``[qmin, qmax]``,
0 where the clamp saturates). Both come from ``torch.fake_quantize_per_tensor_affine`` and
``torch.fake_quantize_per_channel_affine``, which round half to even as ONNX ``QuantizeLinear``
and TensorRT do, so the exported QDQ model computes the same numbers.

Weights: per-output-channel symmetric int8 in ``[-127, 127]`` (``s_c = max|W_c| / 127``,
``z = 0``). Activations: per tensor, symmetric int8 (``z = 0``, ``[-128, 127]``: what TensorRT's
explicit mode accepts) or affine uint8 (``[0, 255]``, ONNX Runtime / OpenVINO only). Ranges are
observed on real inputs before fine-tuning, by one of :data:`OBSERVERS`:

- ``percentile``: per batch the 0.01 % / 99.99 % quantiles of the values (exact, ``kthvalue``),
  averaged over batches: outliers do not stretch the grid;
- ``histogram``: PyTorch's ``HistogramObserver`` (the range minimising the L2 quantization
  error over a 2048-bin histogram);
- ``minmax``: the extremes (kept for comparison; measured worst).

Then frozen, or (``ema=True``) tracked by an exponential moving average while fine-tuning.
"""

from __future__ import annotations

from typing import Any, List, Tuple

import torch
from torch import nn

from ..errors import EdgeqError, choice_error

ACT_DTYPES = {"int8": (-128, 127), "uint8": (0, 255)}
WEIGHT_RANGE = (-127, 127)
OBSERVERS = ("percentile", "histogram", "minmax")
PERCENTILE = 99.99
EPS = 1e-8


def fake_quantize(
    x: torch.Tensor, scale: torch.Tensor, zero_point: torch.Tensor, qmin: int, qmax: int
) -> torch.Tensor:
    """Per-tensor fake quantization of ``x`` (straight-through gradient), torch's kernel."""
    s = scale.detach().to(torch.float32).reshape(1)
    z = zero_point.detach().round().to(torch.int32).reshape(1)
    return torch.fake_quantize_per_tensor_affine(x, s, z, int(qmin), int(qmax))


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
    """Per-channel symmetric int8 fake quantization of a conv weight (straight-through gradient)."""
    scale = weight_scales(weight).reshape(-1).to(torch.float32)
    zero = torch.zeros(weight.shape[0], dtype=torch.int32)
    return torch.fake_quantize_per_channel_affine(weight, scale, zero, 0, *WEIGHT_RANGE)


def _quantiles(x: torch.Tensor, p: float) -> Tuple[float, float]:
    """Exact (100 - p) % and p % quantiles of ``x`` by ``kthvalue`` (torch.quantile caps the size)."""
    flat = x.detach().reshape(-1).float()
    n = flat.numel()
    k_hi = min(n, max(1, int(round(n * p / 100.0))))
    k_lo = max(1, n - k_hi + 1)
    return float(flat.kthvalue(k_lo).values), float(flat.kthvalue(k_hi).values)


class ActivationQuantizer(nn.Module):
    """Per-tensor activation fake-quant whose range comes from an observer (see the module docstring).

    ``observing`` (after construction or :meth:`start_observing`): record, pass the input through;
    :meth:`finish_observing` fixes ``lo`` / ``hi``; then it quantizes, the range frozen or (``ema``)
    updated with ``momentum`` on every training forward.
    """

    def __init__(
        self, dtype: str = "int8", observer: str = "percentile", ema: bool = False, momentum: float = 0.01
    ) -> None:
        super().__init__()
        if dtype not in ACT_DTYPES:
            raise choice_error("activation dtype", dtype, list(ACT_DTYPES))
        if observer not in OBSERVERS:
            raise choice_error("observer", observer, list(OBSERVERS))
        self.dtype, self.observer, self.ema, self.momentum = dtype, observer, bool(ema), float(momentum)
        self.register_buffer("lo", torch.tensor(float("inf")))
        self.register_buffer("hi", torch.tensor(float("-inf")))
        self.start_observing()

    def start_observing(self) -> None:
        self.observing = True
        self.lo.fill_(float("inf"))
        self.hi.fill_(float("-inf"))
        self._seen: List[Tuple[float, float]] = []
        self._hist: Any = None
        if self.observer == "histogram":
            from torch.ao.quantization.observer import HistogramObserver

            sym = self.dtype == "int8"
            self._hist = HistogramObserver(
                dtype=torch.qint8 if sym else torch.quint8,
                qscheme=torch.per_tensor_symmetric if sym else torch.per_tensor_affine,
            )

    def finish_observing(self) -> None:
        """Fix the range from what was observed; refuses if nothing was."""
        if self.observer == "histogram" and self._hist is not None and torch.isfinite(self._hist.min_val):
            scale, zero = (float(v) for v in self._hist.calculate_qparams())
            qmin, qmax = (-128, 127) if self.dtype == "int8" else (0, 255)
            self.lo.fill_((qmin - zero) * scale)
            self.hi.fill_((qmax - zero) * scale)
        elif self.observer == "percentile" and self._seen:
            self.lo.fill_(sum(v[0] for v in self._seen) / len(self._seen))
            self.hi.fill_(sum(v[1] for v in self._seen) / len(self._seen))
        if not self.calibrated:
            raise EdgeqError(
                "activation quantizer was never calibrated; run calibrate() on real inputs first"
            )
        self.observing = False
        self._hist, self._seen = None, []

    @property
    def calibrated(self) -> bool:
        return bool(torch.isfinite(self.lo) and torch.isfinite(self.hi))

    def qparams(self) -> Tuple[float, int]:
        if not self.calibrated:
            raise EdgeqError(
                "activation quantizer was never calibrated; run calibrate() on real inputs first"
            )
        return affine_qparams(float(self.lo), float(self.hi), self.dtype)

    def _observe(self, x: torch.Tensor) -> None:
        with torch.no_grad():
            self.lo.copy_(torch.minimum(self.lo, x.min()))
            self.hi.copy_(torch.maximum(self.hi, x.max()))
            if self.observer == "percentile":
                self._seen.append(_quantiles(x, PERCENTILE))
            elif self._hist is not None:
                self._hist(x.detach().float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.observing:
            self._observe(x)
            return x
        if self.ema and self.training:
            with torch.no_grad():
                m = self.momentum
                lo, hi = (
                    _quantiles(x, PERCENTILE)
                    if self.observer == "percentile"
                    else (float(x.min()), float(x.max()))
                )
                self.lo.mul_(1 - m).add_(m * lo)
                self.hi.mul_(1 - m).add_(m * hi)
        scale, zero = self.qparams()
        qmin, qmax = ACT_DTYPES[self.dtype]
        return fake_quantize(x, x.new_tensor(scale), x.new_tensor(float(zero)), qmin, qmax)

    def extra_repr(self) -> str:
        return (
            f"dtype={self.dtype}, observer={self.observer}, ema={self.ema}, range=[{float(self.lo):.4g}, "
            f"{float(self.hi):.4g}]"
        )
