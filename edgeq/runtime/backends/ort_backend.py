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
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..onnx_meta import model_source
from ..spec import ModelSpec
from ..timing import available_cores
from .base import Backend, Feeds, flag_option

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
        so = session_options(ort, self.threads, self.spin)
        available = ort.get_available_providers()
        providers: List[str] = ["CPUExecutionProvider"]
        if "CUDAExecutionProvider" in available and not options.get("cpu_only", False):
            providers.insert(0, "CUDAExecutionProvider")
        try:
            source = model_source(self.model_path)  # bytes for a name that is not UTF-8
            self.session = ort.InferenceSession(source, so, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types (Fail, InvalidGraph, ...)
            raise EdgeqError(f"{self.name}: cannot load '{self.model_path}': {first_line(e)}") from None
        self.providers = self.session.get_providers()
        self.compute = compute_precision(self.session.get_session_options())
        self._graph_io(
            [(i.name, i.shape) for i in self.session.get_inputs()],
            [(o.name, o.shape) for o in self.session.get_outputs()],
        )
        self._output_names = list(self.outputs)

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

    def _infer_impl(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        return dict(zip(self._output_names, self.session.run(self._output_names, dict(feeds))))

    def close(self) -> None:
        self.session = None  # type: ignore[assignment]

    @classmethod
    def float_precision(cls) -> Optional[str]:
        """The precision edgeq's session options give float layers, read back from them."""
        import onnxruntime as ort

        return compute_precision(session_options(ort, 1))

    def facts(self) -> Dict[str, Any]:
        return dict(super().facts(), device=self._device(), providers=list(self.providers), spin=self.spin)

    def _device(self) -> str:
        return "CUDA" if self.providers and self.providers[0] == "CUDAExecutionProvider" else "CPU"

    def _describe_impl(self) -> str:
        spin = ", spinning" if self.spin else ""
        return (
            f"{self.name} (onnxruntime {self._device()}, {self.precision}, float layers {self.compute}, "
            f"{self.threads} threads{spin})"
        )


#: The session option that lets ONNX Runtime's CPU GEMMs run in bf16 (its fast-math mode); edgeq
#: leaves it off, and :func:`compute_precision` reads it back from the session.
BF16_FASTMATH = "mlas.enable_gemm_fastmath_arm64_bfloat16"


def session_options(ort: Any, threads: int, spin: bool = False) -> Any:
    """The session options edgeq runs ONNX Runtime with: all graph optimisations, ``threads``
    intra-op threads, one inter-op thread, sequential, spinning as asked, fp32 GEMMs."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return so


def compute_precision(so: Any) -> str:
    """The precision ONNX Runtime computes float layers at under the session options ``so``:
    ``bf16`` with its bf16 fast-math GEMMs on, else ``f32`` (its CPU and CUDA providers run
    float32 arithmetic unless asked otherwise)."""
    try:
        on = str(so.get_session_config_entry(BF16_FASTMATH)).strip() == "1"
    except Exception:  # noqa: BLE001 - an entry never set raises in some ORT versions
        on = False
    return "bf16" if on else "f32"
