"""Raw ONNX Runtime and OpenVINO sessions opened as edgeq's backends open them.

A test that needs a library's own session (to compare an exporter's file against a reference,
below edgeq's Runtime) gets it here, so it measures the arithmetic edgeq runs: OpenVINO's CPU
plugin compiles float layers in bf16 by default on a CPU with bf16 units (AVX512_BF16, AMX), and
edgeq pins fp32 (``compile_config``); ONNX Runtime runs the CPU provider at fp32 on every CPU.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np
import pytest

from edgeq.runtime.timing import available_cores

Model = Union[str, Path, bytes]


def ort_session(model: Model, threads: Optional[int] = None):  # type: ignore[no-untyped-def]
    """An ``onnxruntime.InferenceSession`` on the CPU provider with edgeq's thread count."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads) if threads is not None else available_cores()
    so.inter_op_num_threads = 1
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, so, providers=["CPUExecutionProvider"])


def openvino_compiled(model: Model, threads: Optional[int] = None):  # type: ignore[no-untyped-def]
    """An OpenVINO compiled model on the CPU with edgeq's settings (fp32 float layers)."""
    ov = pytest.importorskip("openvino")
    from edgeq.runtime.backends.openvino_backend import compile_config

    core = ov.Core()
    read = core.read_model(model) if isinstance(model, bytes) else core.read_model(str(model))
    config = compile_config(threads if threads is not None else available_cores())
    return core.compile_model(read, "CPU", config)


def openvino_precision(compiled) -> str:  # type: ignore[no-untyped-def]
    """The inference precision a compiled OpenVINO model runs at (``f32``, ``bf16``, ...)."""
    hint = compiled.get_property("INFERENCE_PRECISION_HINT")
    return str(hint.to_string() if hasattr(hint, "to_string") else hint)


def run_first_output(session) -> Callable[[np.ndarray], np.ndarray]:  # type: ignore[no-untyped-def]
    """``x -> first output`` for an ORT session or an OpenVINO compiled model with one input."""
    if hasattr(session, "get_inputs"):
        name = session.get_inputs()[0].name
        return lambda x: session.run(None, {name: x})[0]
    return lambda x: session(x)[0]
