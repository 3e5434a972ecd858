"""Runs a cells graph (crops + masks -> cell Q blocks) on ONNX Runtime, OpenVINO or TensorRT.

All blocks of a step go in one call (the batch axis is dynamic; the crop side is fixed by the
graph). On TensorRT (backend ``trt``) the graph runs as the FP16 engine ``<cells stem>.trt-fp16.engine``
beside it, built by ``edgeq build-engine X.int8.onnx --refine K`` with one optimisation profile
whose batch axis (on every input) runs 1 .. :func:`batch_range`'s max, and run by
:class:`edgeq.runtime.trt.runner.CellsEngineRunner`. Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..timing import available_cores
from .cells import CellGeometry, CellPlan

BACKENDS = ("ort", "openvino", "trt")
#: The blocks :func:`edgeq.runtime.refine.choice.typical_size` measures a step with when the file
#: stores no mean (the engine's profile covers it too).
TYPICAL_BLOCKS = 8


def typical_blocks(cells: Any) -> int:
    """Cell blocks a typical step re-scores: the file's calibrated mean (``windows_mean`` of its
    cells entry), rounded up; :data:`TYPICAL_BLOCKS` for a file that stores none."""
    mean = getattr(cells, "windows_mean", None) if cells is not None else None
    return max(1, int(math.ceil(mean))) if mean else TYPICAL_BLOCKS


def engine_path(cells_graph: Path) -> Path:
    """``X.cells.onnx`` -> ``X.cells.trt-fp16.engine`` beside it (what ``build-engine --refine``
    writes and a ``trt-*`` Refiner looks for)."""
    return cells_graph.with_name(f"{cells_graph.stem}.trt-fp16.engine")


def blocks_per_rotation(geometry: CellGeometry) -> int:
    """The most blocks :func:`~edgeq.runtime.refine.cells.plan_windows` sends for one rotation:
    more would cost at least one rotation (``windows * block_cost >= 1``), and that rotation is
    re-scored whole instead; nor can the greedy cover use more than the distinct windows of a
    map (each window covers a cell no earlier one did)."""
    cost = float(geometry.block_cost)
    distinct = (geometry.output_size - geometry.block + 1) ** 2
    if cost <= 0:
        return distinct
    w = min(distinct, int(math.floor(1.0 / cost)))
    while w > 0 and w * cost >= 1.0:  # the plan's own float test, not the rounded quotient
        w -= 1
    while w < distinct and (w + 1) * cost < 1.0:
        w += 1
    return w


def batch_range(geometry: CellGeometry, cells: Any, num_rotations: int) -> Tuple[int, int]:
    """(opt, max) crop blocks of one step for the cells engine's profile.

    max: the rotations the cells mode considers (the entry's cap, at most K) times
    :func:`blocks_per_rotation`, a bound no step of the plan exceeds; or the size the path choice
    measures with, if larger. opt: the entry's calibrated mean blocks per step, rounded up
    (:data:`TYPICAL_BLOCKS` without one), at most max."""
    per = blocks_per_rotation(geometry)
    bound = min(int(cells.cap), int(num_rotations)) * per
    opt = typical_blocks(cells)
    hi = max(1, bound, opt)
    return min(opt, hi), hi


def on_tensorrt(main_backend: str, refine_backend: str) -> bool:
    """Whether the float side runs on TensorRT: ``refine_backend`` a ``trt-*`` one, or ``auto``
    beside a ``trt-*`` main backend (the twin then runs as its FP16 engine)."""
    b = refine_backend.strip().lower()
    return b.startswith("trt-") or (b == "auto" and main_backend.startswith("trt-"))


def open_engine(engine: Path, plan: CellPlan, model_path: Path, entry: Any, spec: Any) -> CellsRunner:
    """The cells graph's engine ``engine`` for the INT8 file ``model_path`` whose refine entry is
    ``entry``: built from that cells graph (its sha256), for this spec, on this TensorRT and GPU."""
    rebuild = f"edgeq build-engine {model_path.name} --refine {entry.default_k}"
    options = {"spec": spec, "source_sha256": entry.cells.sha256, "rebuild": rebuild}
    return CellsRunner(engine, plan, "trt", engine=options)


def missing_engine_note(model_path: Path, cells_model: str, k: int) -> str:
    """What a ``trt-*`` Refiner says when the cells graph has no engine beside the file."""
    name = engine_path(model_path.parent / cells_model).name
    return (
        f"no TensorRT engine of the cells graph beside '{model_path.name}' ({name}; "
        f"'edgeq build-engine {model_path.name} --refine {k}' builds it)"
    )


class CellsRunner:
    """One loaded cells graph; ``__call__(feeds) -> (n, 2, m, m)``."""

    def __init__(
        self,
        path: Path,
        plan: CellPlan,
        backend: str = "ort",
        threads: Optional[int] = None,
        engine: Optional[Dict[str, Any]] = None,
    ) -> None:
        """``path``: the cells graph, or for ``trt`` its engine; ``engine``: the
        :class:`~edgeq.runtime.trt.runner.CellsEngineRunner` options (``spec``, ``source_sha256``
        = the cells graph's, ``rebuild``: the command named when the engine does not fit)."""
        if backend not in BACKENDS:
            raise EdgeqError(f"cells backend {backend!r} is not accepted; valid: {', '.join(BACKENDS)}")
        self.path, self.plan, self.backend = Path(path), plan, backend
        self.threads = int(threads) if threads is not None else available_cores()
        names = plan.input_names()
        self.session = self.compiled = self.request = self.engine = None
        if backend == "trt":
            from ..trt.runner import CellsEngineRunner

            self.engine = CellsEngineRunner(self.path, **(engine or {}))
            if self.engine.input_names != names:
                got = self.engine.input_names
                self.close()
                raise EdgeqError(
                    f"cells engine '{self.path.name}' takes inputs {got}; its geometry needs {names}"
                )
            return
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
                f"cells graph '{self.path.name}' takes inputs {sorted(got)}; its geometry needs "
                f"{sorted(names)}"
            )

    def __call__(self, feeds: Dict[str, np.ndarray]) -> np.ndarray:
        if self.backend == "trt":
            return self.engine.run(feeds)  # type: ignore[union-attr]
        if self.backend == "ort":
            return np.asarray(self.session.run([self.output_name], feeds)[0])
        self.request.infer(feeds)
        return np.array(self.request.get_output_tensor(0).data, copy=True)

    def describe(self) -> str:
        if self.backend == "trt":
            e = self.engine
            info = e.info if e is not None else None
            facts = f"TensorRT {info.trt_version}, {info.device_name}, fp16, " if info is not None else ""
            blocks = f"{e.min_batch}..{e.max_batch} blocks" if e is not None else "closed"
            return f"cells graph on TensorRT ({self.path.name}: {facts}{blocks})"
        lib = "onnxruntime" if self.backend == "ort" else "OpenVINO"
        return f"cells graph on {lib} ({self.threads} threads)"

    def close(self) -> None:
        if self.engine is not None:
            self.engine.close()
        self.session = self.compiled = self.request = self.engine = None
