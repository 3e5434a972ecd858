"""OpenVINO backend ``openvino``: the same QDQ INT8 or fp32 .onnx, compiled for the CPU.

OpenVINO reads the ONNX file directly; QuantizeLinear/DequantizeLinear pairs become its
low-precision (INT8) kernels, an fp32 file runs in fp32 (the precision hint is pinned to f32 so
a CPU with bf16 units does not silently lower it). Latency hint, one stream, one infer request
reused. Threads default to the cores the process may use; ``pin`` (option, default off) sets
``ENABLE_CPU_PINNING``: pinned workers wait for their own core when a competitor holds it,
unpinned ones move (docs/benchmarking.md has the measurement); ``streams`` sets NUM_STREAMS.
Optional: ``pip install 'edgeq[openvino]'``. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..spec import ModelSpec
from ..timing import available_cores
from .base import Backend, flag_option


def compile_config(threads: int, streams: int = 1, pin: bool = False) -> Dict[str, Any]:
    """The CPU plugin's settings edgeq compiles with: fp32 arithmetic for float layers (the plugin's
    own default is bf16 on a CPU with bf16 units), latency hint, ``threads`` inference threads."""
    return {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_PRECISION_HINT": "f32",
        "INFERENCE_NUM_THREADS": int(threads),
        "NUM_STREAMS": int(streams),
        "ENABLE_CPU_PINNING": bool(pin),
    }


class OpenVINOBackend(Backend):
    """A compiled OpenVINO model and its infer request."""

    OPTIONS: Tuple[str, ...] = ("device", "pin", "streams")

    name = "openvino"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        options = self.options
        ov = self._require("openvino")
        self.device = str(options.get("device", "CPU"))
        self.precision = str(self.file_info.get("precision", "fp32"))
        self.threads = int(threads) if threads is not None else available_cores()
        self.pin = flag_option(options.get("pin", False), "pin")
        streams = options.get("streams", 1)
        if not str(streams).isdigit() or int(streams) < 1:
            raise EdgeqError(f"option streams={streams!r} is not accepted; expected a positive int")
        config = compile_config(self.threads, int(streams), self.pin)
        try:
            core = ov.Core()
            model = core.read_model(str(self.model_path))
            self.compiled = core.compile_model(model, self.device, config)
        except Exception as e:  # OpenVINO raises RuntimeError with multi-line C++ traces
            raise EdgeqError(
                f"{self.name}: cannot compile '{self.model_path}' for {self.device}: {first_line(e)}"
            ) from None
        self.request = self.compiled.create_infer_request()

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        # share_inputs: OpenVINO reads the caller's buffer in place (no 6.5 MB copy at R = 160);
        # the output tensor is reused by the next call, so it is copied out (51 KB).
        self.request.infer({0: batch}, share_inputs=True)
        return np.array(self.request.get_output_tensor(0).data, dtype=np.float32, copy=True)

    def close(self) -> None:
        self.request = None
        self.compiled = None

    def _describe_impl(self) -> str:
        pin = ", pinned" if self.pin else ""
        return f"{self.name} (OpenVINO {self.device}, {self.precision}, {self.threads} threads{pin})"
