"""Quantization-aware training (docs/design.md §6): fake quantization (torch's kernels, straight-through
estimator), BN-folded QAT networks of the FCN family, fine-tuning, and QDQ ONNX export.

``edgeq qat CKPT --data DIR | --sim -o OUT.onnx`` runs :func:`edgeq.qat.finetune.run_qat`. Needs torch.
"""

from __future__ import annotations

from .fakequant import ActivationQuantizer, fake_quantize, quantize_weight
from .finetune import QATConfig, QATResult, run_qat
from .model import QATNet, QuantConv

__all__ = [
    "ActivationQuantizer",
    "QATConfig",
    "QATNet",
    "QATResult",
    "QuantConv",
    "fake_quantize",
    "quantize_weight",
    "run_qat",
]
