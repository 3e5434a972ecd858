"""An FCN with BatchNorm folded and fake quantization inserted, ready for QAT and QDQ export.

``QATNet.from_model(fcn)`` folds every Conv-BN pair (``torch.nn.utils.fusion.fuse_conv_bn_eval``,
eval statistics) and replaces each ConvBN block by a :class:`QuantConv`: fake-quantized input
activation (per tensor), fake-quantized weight (per output channel), conv with the folded bias,
ReLU. The 1x1 head stays in float by default, as ``edgeq calibrate`` keeps it (its 2 output
channels carry the Q values the argmax compares; quantizing it gains nothing measurable);
``quantize_head=True`` quantizes it too. The layer list is exactly what the QDQ exporter writes.
"""

from __future__ import annotations

from typing import Iterable, List

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ..errors import EdgeqError
from .fakequant import ActivationQuantizer, quantize_weight


class QuantConv(nn.Module):
    """Conv2d (folded bias) with optional fake-quantized input and weight, then optional ReLU."""

    def __init__(
        self, conv: nn.Conv2d, relu: bool, quantize: bool, act_dtype: str, observer: str, ema: bool = False
    ) -> None:
        super().__init__()
        if conv.groups != 1 or conv.dilation != (1, 1) or isinstance(conv.padding, str):
            raise EdgeqError("QAT supports plain convolutions (groups 1, dilation 1, numeric padding)")
        self.weight = nn.Parameter(conv.weight.detach().clone())
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(conv.out_channels)
        self.bias = nn.Parameter(bias)
        self.stride = tuple(conv.stride)
        self.padding = tuple(conv.padding)
        self.relu = relu
        self.quantize = quantize
        self.act_quant = ActivationQuantizer(act_dtype, observer, ema) if quantize else None

    def quantized_weight(self) -> torch.Tensor:
        return quantize_weight(self.weight) if self.quantize else self.weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.act_quant is not None:
            x = self.act_quant(x)
        y = F.conv2d(x, self.quantized_weight(), self.bias, self.stride, self.padding)
        return F.relu(y) if self.relu else y


def _conv_bn_relu_blocks(model: nn.Module) -> List[nn.Module]:
    """The FCN's ConvBN blocks (Sequential conv / bn / relu), in forward order."""
    blocks = [
        m for m in model.modules() if isinstance(m, nn.Sequential) and hasattr(m, "conv") and hasattr(m, "bn")
    ]
    if not blocks or not hasattr(model, "head") or not isinstance(model.head, nn.Conv2d):
        raise EdgeqError(
            f"QAT supports the FCN family (ConvBN blocks + 1x1 head); got {type(model).__name__}"
        )
    return blocks


class QATNet(nn.Module):
    """Folded, fake-quantized FCN: (N, 4, R, R) -> (N, 2, 20, 20)."""

    def __init__(self, layers: Iterable[QuantConv]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)

    @classmethod
    def from_model(
        cls,
        model: nn.Module,
        act_dtype: str = "int8",
        observer: str = "percentile",
        quantize_head: bool = False,
        ema: bool = False,
    ) -> QATNet:
        """Fold BN (eval statistics) of a trained FCN and insert fake quantization."""
        model = model.eval()
        layers = []
        for block in _conv_bn_relu_blocks(model):
            folded = fuse_conv_bn_eval(block.conv, block.bn)
            layers.append(QuantConv(folded, True, True, act_dtype, observer, ema))
        layers.append(QuantConv(model.head, False, quantize_head, act_dtype, observer, ema))
        return cls(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return x

    def quantizers(self) -> List[ActivationQuantizer]:
        return [layer.act_quant for layer in self.layers if layer.act_quant is not None]

    @torch.no_grad()
    def calibrate(self, batches: Iterable[torch.Tensor]) -> int:
        """Observe activation ranges on float inputs, then quantize; returns the batches seen."""
        for q in self.quantizers():
            q.start_observing()
        n = 0
        was_training = self.training
        self.eval()
        for b in batches:
            self(b)
            n += 1
        self.train(was_training)
        if n == 0:
            raise EdgeqError(
                "QAT calibration got no batches; give heightmaps (data_dir=DIR) or use sim=True",
                params=("data_dir", "sim"),
            )
        for q in self.quantizers():
            q.finish_observing()
        return n
