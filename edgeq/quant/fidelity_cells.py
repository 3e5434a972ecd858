"""The cells row of a fidelity report, run on the deployed cells graph.

A cells step re-scores crops through the twin's cells graph, a file of its own: its values equal
the twin's full pass only when it is the right graph, cut correctly. So the report's cells row
never takes them from the twin's full pass; it runs the graph the way a ``Runtime`` does, through
the runtime's refined step (:func:`edgeq.runtime.refine.refined_step`):

- :class:`FileRefiner` (``edgeq compare``): the INT8 file's own :class:`~edgeq.runtime.refine.Refiner`,
  opened on its file set as ``Runtime(int8, refine="cells")`` opens it (every check it makes at
  open, the cells engine beside a TensorRT model), each state decided by ``Refiner.decide``; its
  twin is the twin the report's rotation rows use when the reference model is not the twin;
- :class:`GraphCells` (``edgeq calibrate``, before the file set exists): the cells graph that is
  about to be deployed (the same bytes, whose sha256 the INT8 file records) on ONNX Runtime, as
  the Refiner runs it on the CPU, with the whole rotations a step may ask for taken from the
  twin's own pass (there the reference model is the twin).

Both answer ``decide(mode, batch, net_int8, depth, twin_net) -> (action, coarse, record)`` for one
state and its ``Mode("cells", ...)``. Torch-free.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Tuple

import numpy as np

from ..runtime.postprocess import Postprocessor


class GraphCells:
    """A cells graph file opened as the Refiner opens it on the CPU (ONNX Runtime, its inputs
    checked against the plan's) and run through the runtime's refined step."""

    def __init__(self, path: Path, geometry: Any, post: Postprocessor, threads: Optional[int] = None) -> None:
        from ..runtime.backends import open_backend
        from ..runtime.refine import CellPlan, CellRule

        self.post = post
        self.plan = CellPlan(geometry)
        self.rule = CellRule(post)
        self.graph, _, _ = open_backend("ort-fp32", Path(path), threads, cpu_only=True)
        self.graph.expect_inputs(self.plan.input_names())

    def decide(
        self, mode: Any, batch: np.ndarray, net_int8: np.ndarray, depth: np.ndarray, twin_net: np.ndarray
    ) -> Tuple[Any, np.ndarray, Any]:
        from ..runtime.refine import FloatSide, StepInput, refined_step

        plan, graph = self.plan, self.graph

        def cells(windows: np.ndarray) -> np.ndarray:
            return graph.infer(plan.feeds(batch, windows))[graph.output_name]

        side = FloatSide(lambda sel: twin_net[sel], cells, self.rule, plan.block, plan.geometry.block_cost)
        return refined_step(self.post, mode, StepInput(net_int8, depth, None), side)

    def close(self) -> None:
        self.graph.close()


def twin_backend(int8_backend: str) -> str:
    """The twin's backend a report's Refiner opens: what ``refine_backend="auto"`` runs beside a
    TensorRT INT8 model (the twin's and the cells graph's FP16 engines), else ONNX Runtime fp32,
    the report's reference backend (auto's fastest fp32 backend here would time the choice first)."""
    return "auto" if int8_backend.strip().lower().startswith("trt-") else "ort-fp32"


class FileRefiner:
    """An INT8 file's own Refiner: the re-scoring stage a ``Runtime`` runs on its file set, opened
    in cells mode when the file has a cells rule (``cells``), else on its twin alone (the k best
    rotations: no cells graph is opened)."""

    def __init__(
        self, path: Path, spec: Any, info: Any, backend: str, cells: bool, threads: Optional[int] = None
    ) -> None:
        from ..runtime.refine import RefineOptions, Refiner

        word = "cells" if cells else 1
        options = RefineOptions(word, twin_backend(backend), threads)
        self.refiner = Refiner(Path(path), spec, info, backend, options)

    @property
    def twin(self) -> Any:
        """The file's float twin, opened and checked by the Refiner (its backend)."""
        return self.refiner.twin

    def decide(
        self, mode: Any, batch: np.ndarray, net_int8: np.ndarray, depth: np.ndarray, twin_net: np.ndarray
    ) -> Tuple[Any, np.ndarray, Any]:
        self.refiner.set_mode(mode)
        return self.refiner.decide(batch, net_int8, depth, None)

    def close(self) -> None:
        self.refiner.close()
