"""ONNX Runtime backends ``ort-fp32`` and ``ort-int8``: one session, one batched call per step.

``ort-int8`` runs a QDQ INT8 file (``edgeq.info`` precision ``int8-qdq``); ONNX Runtime fuses
the QuantizeLinear/DequantizeLinear pairs into integer kernels. Each backend refuses a file of
the other precision, so a benchmark row always says what it ran. The CUDA execution provider is
used when this onnxruntime build has it, else the CPU one. Torch-free, Python 3.8 compatible.

Threads default to the cores the process may use (``available_cores``). ``spin`` (option, default
off) sets ``session.intra_op.allow_spinning``: spinning workers save a little on an idle
machine but burn the core a competitor needs, so a step under one CPU-bound competitor was
several times slower with it on (docs/benchmarking.md has the measurement).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..spec import ModelSpec
from ..timing import available_cores
from .base import Backend, flag_option

_EXPECTED = {"ort-fp32": "fp32", "ort-int8": "int8-qdq"}


class OrtBackend(Backend):
    """An ``onnxruntime.InferenceSession`` on an edgeq .onnx file."""

    OPTIONS: Tuple[str, ...] = ("cpu_only", "spin")

    name = "ort-fp32"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        options = self.options
        self.precision = self._check_precision()
        ort = self._require("onnxruntime")
        self.threads = int(threads) if threads is not None else available_cores()
        self.spin = flag_option(options.get("spin", False), "spin")
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spin else "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        available = ort.get_available_providers()
        providers: List[str] = ["CPUExecutionProvider"]
        if "CUDAExecutionProvider" in available and not options.get("cpu_only", False):
            providers.insert(0, "CUDAExecutionProvider")
        try:
            self.session = ort.InferenceSession(str(self.model_path), so, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types (Fail, InvalidGraph, ...)
            raise EdgeqError(f"{self.name}: cannot load '{self.model_path}': {first_line(e)}") from None
        self.providers = self.session.get_providers()
        inputs = self.session.get_inputs()
        outputs = self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise EdgeqError(
                f"{self.name}: '{self.model_path}' has {len(inputs)} inputs and {len(outputs)} outputs; "
                "expected 1 and 1"
            )
        self.input_name = inputs[0].name
        self.any_batch = not isinstance(inputs[0].shape[0], int)  # a symbolic (dynamic) batch axis
        self.output_name = outputs[0].name

    def _check_precision(self) -> str:
        """The file's precision (its ``edgeq.info``, which the table read: ``file_info``), refused
        when this row runs the other one."""
        precision = str(self.file_info.get("precision", "fp32"))
        want = _EXPECTED.get(self.name)
        if want is not None and precision != want:
            other = "ort-fp32" if precision == "fp32" else "ort-int8"
            hint = "quantize it first (edgeq calibrate) or use" if want == "int8-qdq" else "use"
            raise EdgeqError(
                f"{self.name} runs {want} models but '{self.model_path.name}' is {precision} "
                f"(edgeq.info precision); {hint} backend={other}",
                params=("backend",),
            )
        return precision

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        return self.session.run([self.output_name], {self.input_name: batch})[0]

    def close(self) -> None:
        self.session = None  # type: ignore[assignment]

    def _describe_impl(self) -> str:
        dev = "CUDA" if self.providers and self.providers[0] == "CUDAExecutionProvider" else "CPU"
        spin = ", spinning" if self.spin else ""
        return f"{self.name} (onnxruntime {dev}, {self.precision}, {self.threads} threads{spin})"
