"""OpenVINO backends ``openvino`` and ``openvino-bf16``: the same .onnx, compiled for the CPU.

OpenVINO reads the ONNX file directly; QuantizeLinear/DequantizeLinear pairs become its
low-precision (INT8) kernels. Float layers run at the precision hint edgeq compiles with:
``f32`` for ``openvino`` (the CPU plugin's own default is bf16 on a CPU with bf16 units, so it is
pinned), ``bf16`` for ``openvino-bf16``, a bench peer that shows what that default would cost in
decisions; it starts only on a CPU with bf16 units (:func:`bf16_units`) and refuses an INT8 file.
The precision in force is read back from the compiled model (``compute`` in ``facts()``) and
checked against the hint. Latency hint, one stream, one infer request reused. Threads default to
the cores the process may use; ``pin`` (option, default off) sets ``ENABLE_CPU_PINNING``: pinned
workers wait for their own core when a competitor holds it, unpinned ones move
(docs/benchmarking.md has the measurement); ``streams`` sets NUM_STREAMS. Optional:
``pip install 'edgeq[openvino]'``. Torch-free, Python 3.8 compatible.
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

#: /proc/cpuinfo flags of bf16 arithmetic units (x86 AVX512_BF16 and AMX, Arm's bf16).
BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def compile_config(threads: int, streams: int = 1, pin: bool = False, hint: str = "f32") -> Dict[str, Any]:
    """The CPU plugin's settings edgeq compiles with: float layers at ``hint`` (``f32``; the
    plugin's own default is bf16 on a CPU with bf16 units), latency hint, ``threads`` inference
    threads."""
    return {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_PRECISION_HINT": hint,
        "INFERENCE_NUM_THREADS": int(threads),
        "NUM_STREAMS": int(streams),
        "ENABLE_CPU_PINNING": bool(pin),
    }


def bf16_units() -> Optional[str]:
    """This CPU's bf16 flag (``avx512_bf16``, ``amx_bf16``), or None when it has none."""
    from ..cpu import cpu_facts

    flags = cpu_facts()[2]
    return next((f for f in BF16_FLAGS if f in flags), None)


def precision_in_force(compiled: Any) -> str:
    """The precision a compiled model runs float layers at (``f32``, ``bf16``, ``f16``), read back."""
    hint = compiled.get_property("INFERENCE_PRECISION_HINT")
    text = str(hint.to_string() if hasattr(hint, "to_string") else hint)
    return {"float32": "f32", "bfloat16": "bf16", "float16": "f16"}.get(text, text)


class OpenVINOBackend(Backend):
    """A compiled OpenVINO model and its infer request."""

    OPTIONS: Tuple[str, ...] = ("device", "pin", "streams")

    name = "openvino"
    #: INFERENCE_PRECISION_HINT of the float layers
    HINT = "f32"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        options = self.options
        self._check_file()
        ov = self._require("openvino")
        self.device = str(options.get("device", "CPU"))
        self.threads = int(threads) if threads is not None else available_cores()
        self.pin = flag_option(options.get("pin", False), "pin")
        streams = options.get("streams", 1)
        if not str(streams).isdigit() or int(streams) < 1:
            raise EdgeqError(f"option streams={streams!r} is not accepted; expected a positive int")
        config = compile_config(self.threads, int(streams), self.pin, self.HINT)
        try:
            core = ov.Core()
            source = model_source(self.model_path)  # bytes for a name that is not UTF-8
            model = core.read_model(source) if isinstance(source, str) else core.read_model(source, b"")
            self.compiled = core.compile_model(model, self.device, config)
        except Exception as e:  # OpenVINO raises RuntimeError with multi-line C++ traces
            raise EdgeqError(
                f"{self.name}: cannot compile '{self.model_path}' for {self.device}: {first_line(e)}"
            ) from None
        self.compute = precision_in_force(self.compiled)
        if self.compute != self.HINT:
            raise EdgeqError(
                f"{self.name}: OpenVINO compiled '{self.model_path.name}' at {self.compute}, not the "
                f"{self.HINT} edgeq asked for (INFERENCE_PRECISION_HINT)"
            )
        self._graph_io(
            [(i.get_any_name(), _dims(i)) for i in self.compiled.inputs],
            [(o.get_any_name(), _dims(o)) for o in self.compiled.outputs],
        )
        self._ports = [(name, i) for i, name in enumerate(self.outputs)]
        self.request = self.compiled.create_infer_request()

    @classmethod
    def float_precision(cls) -> Optional[str]:
        """A one-op model compiled with this row's settings, its precision read back."""
        import openvino as ov

        x = ov.opset13.parameter([1, 4], ov.Type.f32)
        model = ov.Model([ov.opset13.relu(x)], [x])
        return precision_in_force(ov.Core().compile_model(model, "CPU", compile_config(1, hint=cls.HINT)))

    def _check_file(self) -> None:
        """Which files this row runs (every precision)."""

    def _infer_impl(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        # share_inputs: OpenVINO reads the caller's buffers in place (no 6.5 MB copy at R = 160);
        # the output tensors are reused by the next call, so they are copied out (51 KB).
        self.request.infer(dict(feeds), share_inputs=True)
        get = self.request.get_output_tensor
        return {name: np.array(get(i).data, dtype=np.float32, copy=True) for name, i in self._ports}

    def close(self) -> None:
        self.request = None
        self.compiled = None

    def facts(self) -> Dict[str, Any]:
        return dict(super().facts(), device=self.device, pin=self.pin)

    def _describe_impl(self) -> str:
        pin = ", pinned" if self.pin else ""
        return (
            f"{self.name} (OpenVINO {self.device}, {self.precision}, float layers {self.compute}, "
            f"{self.threads} threads{pin})"
        )


def _dims(port: Any) -> List[Optional[int]]:
    """A port's dims: an int where static, None where the graph leaves the axis open."""
    return [d.get_length() if d.is_static else None for d in port.get_partial_shape()]


def probe_bf16() -> Optional[str]:
    """Why ``openvino-bf16`` cannot start here (no bf16 units: the plugin would run f32), or None."""
    if bf16_units() is None:
        return (
            "this CPU has no bf16 units (no avx512_bf16 or amx_bf16 flag): OpenVINO runs float "
            "layers at f32 here, as the openvino row does"
        )
    return None


class OpenVINOBF16Backend(OpenVINOBackend):
    """An fp32 file with its float layers compiled at bf16 (OpenVINO's default on a CPU with bf16
    units): a bench peer beside ``torch-bf16``."""

    name = "openvino-bf16"
    HINT = "bf16"
    probe = staticmethod(probe_bf16)

    def _check_file(self) -> None:
        if self.precision != "fp32":
            raise EdgeqError(
                f"{self.name} runs an fp32 file's float layers at bf16; '{self.model_path.name}' is "
                f"{self.precision} (use backend=openvino)",
                params=("backend",),
            )
        why = probe_bf16()
        if why is not None:
            raise EdgeqError(f"{self.name}: {why}")
