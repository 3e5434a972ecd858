"""Runs a cells graph (crops + masks -> cell Q blocks) on ONNX Runtime or OpenVINO.

All blocks of a step go in one call (the batch axis is dynamic; the crop side is fixed by the
graph). A TensorRT engine of the cells graph is built with ``edgeq build-engine --refine`` and run
by :class:`edgeq.runtime.trt.runner` when TensorRT is present. Torch-free, Python 3.8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

from ...errors import EdgeqError, first_line
from ..timing import available_cores
from .cells import CellPlan

BACKENDS = ("ort", "openvino")


class CellsRunner:
    """One loaded cells graph; ``__call__(feeds) -> (n, 2, m, m)``."""

    def __init__(
        self, path: Path, plan: CellPlan, backend: str = "ort", threads: Optional[int] = None
    ) -> None:
        if backend not in BACKENDS:
            raise EdgeqError(f"cells backend {backend!r} is not accepted; valid: {', '.join(BACKENDS)}")
        self.path, self.plan, self.backend = Path(path), plan, backend
        self.threads = int(threads) if threads is not None else available_cores()
        names = plan.input_names()
        try:
            if backend == "ort":
                import onnxruntime as ort

                so = ort.SessionOptions()
                so.intra_op_num_threads = self.threads
                so.inter_op_num_threads = 1
                so.add_session_config_entry("session.intra_op.allow_spinning", "0")
                self.session: Any = ort.InferenceSession(
                    str(self.path), so, providers=["CPUExecutionProvider"]
                )
                got = [i.name for i in self.session.get_inputs()]
                self.output_name = self.session.get_outputs()[0].name
            else:
                import openvino as ov

                core = ov.Core()
                model = core.read_model(str(self.path))
                cfg = {
                    "PERFORMANCE_HINT": "LATENCY",
                    "INFERENCE_PRECISION_HINT": "f32",
                    "INFERENCE_NUM_THREADS": self.threads,
                }
                self.compiled = core.compile_model(model, "CPU", cfg)
                self.request = self.compiled.create_infer_request()
                got = [i.get_any_name() for i in self.compiled.inputs]
        except ImportError as e:
            raise EdgeqError(f"cells graph on {backend}: {first_line(e)}") from None
        except Exception as e:  # the libraries raise their own exception types
            raise EdgeqError(
                f"cells graph '{self.path.name}' cannot be loaded on {backend}: {first_line(e)}"
            ) from None
        if sorted(got) != sorted(names):
            raise EdgeqError(
                f"cells graph '{self.path.name}' takes inputs {sorted(got)}; its geometry needs {sorted(names)}"
            )

    def __call__(self, feeds: Dict[str, np.ndarray]) -> np.ndarray:
        if self.backend == "ort":
            return np.asarray(self.session.run([self.output_name], feeds)[0])
        self.request.infer(feeds)
        return np.array(self.request.get_output_tensor(0).data, copy=True)

    def describe(self) -> str:
        return f"cells graph on {'onnxruntime' if self.backend == 'ort' else 'OpenVINO'} ({self.threads} threads)"

    def close(self) -> None:
        self.session = self.compiled = self.request = None
