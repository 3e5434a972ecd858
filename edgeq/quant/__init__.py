"""INT8 post-training quantization (ONNX Runtime static quantization, QDQ format) judged by decisions.

``calibrate`` (the steps, ``--target``, the fidelity gate), ``ort_quant`` (ORT's quantizer fed with
heightmaps), ``fidelity`` (decision fidelity of any two models on any backends, on policy states),
``mixed`` (per-layer sensitivity and mixed-precision search), ``sweep`` (measuring the defaults).

The names below come from :mod:`edgeq.quant.ptq` (which needs onnx) on first use, so that
``edgeq.quant.fidelity`` (``edgeq compare``, onnxruntime only) imports on a runtime-only install.
"""

from __future__ import annotations

import importlib
from typing import Any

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


def __getattr__(name: str) -> Any:  # PEP 562: lazy public names
    if name in __all__:
        mod = importlib.import_module(".ptq", __name__)
        # bind them all here, so ``edgeq.quant.ptq`` is the function (as an eager import made it)
        globals().update({n: getattr(mod, n) for n in __all__})
        return globals()[name]
    raise AttributeError(f"module 'edgeq.quant' has no attribute {name!r}")
