"""INT8 post-training quantization (ONNX Runtime static quantization, QDQ format)."""

from __future__ import annotations

from .calibrate import (
    ACTIVATIONS,
    METHODS,
    CalibrationOptions,
    CalibrationResult,
    HeightmapCalibrationReader,
    calibrate,
    default_output,
    head_nodes,
)

__all__ = [
    "ACTIVATIONS",
    "METHODS",
    "CalibrationOptions",
    "CalibrationResult",
    "HeightmapCalibrationReader",
    "calibrate",
    "default_output",
    "head_nodes",
]
