"""Export: checkpoint -> ONNX (BatchNorm folded, spec in the metadata, checked, parity-tested)."""

from __future__ import annotations

from .fold import ChannelAffine, FoldReport, fold_batchnorm
from .onnx_export import (
    DEFAULT_OPSET,
    EXPORTERS,
    ExportOptions,
    ExportResult,
    Parity,
    check_parity,
    default_output,
    export_module,
    export_onnx,
    parity_inputs,
)

__all__ = [
    "DEFAULT_OPSET",
    "EXPORTERS",
    "ChannelAffine",
    "ExportOptions",
    "ExportResult",
    "FoldReport",
    "Parity",
    "check_parity",
    "default_output",
    "export_module",
    "export_onnx",
    "fold_batchnorm",
    "parity_inputs",
]
