"""INT8 post-training quantization (ONNX Runtime static quantization, QDQ format) judged by decisions.

``calibrate`` (the steps, ``--target``, the fidelity gate), ``ort_quant`` (ORT's quantizer fed with
heightmaps), ``fidelity`` (decision fidelity of any two models on any backends, on policy states),
``mixed`` (per-layer sensitivity and mixed-precision search), ``sweep`` (measuring the defaults).
"""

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
