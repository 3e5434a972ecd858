"""The cells graph's TensorRT engine: where it lies, the crop blocks its profile covers, how it opens.

``edgeq build-engine X.int8.onnx --precision int8 --refine K`` builds it beside the cells graph as
``<cells stem>.trt-fp32.engine``: fp32 with TF32 off, so the cells it re-scores decide as the CPU's
fp32 cells graph does (FP16's rounding, 2^-11 of a value, is larger than the near-ties the cells
rule exists to settle; docs/design.md). One optimisation profile whose batch axis (on every
input) runs 1 .. :func:`batch_range`'s max; a ``trt-*`` Refiner opens it through the ``trt-fp32``
backend like any engine (:func:`open_engine`). Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Tuple

from ...errors import EdgeqError
from .engine_info import refine_command

#: The blocks the path choice measures a step with when the file stores no mean (the engine's
#: profile covers it too).
TYPICAL_BLOCKS = 8
#: The backend row that runs the cells graph's engine.
BACKEND = "trt-fp32"


def typical_blocks(cells: Any) -> int:
    """Cell blocks a typical step re-scores: the file's calibrated mean (``windows_mean`` of its
    cells entry), rounded up; :data:`TYPICAL_BLOCKS` for a file that stores none."""
    mean = getattr(cells, "windows_mean", None) if cells is not None else None
    return max(1, int(math.ceil(mean))) if mean else TYPICAL_BLOCKS


def engine_path(cells_graph: Path) -> Path:
    """``X.cells.onnx`` -> ``X.cells.trt-fp32.engine`` beside it (what ``build-engine --refine``
    writes and a ``trt-*`` Refiner looks for)."""
    return cells_graph.with_name(f"{cells_graph.stem}.{BACKEND}.engine")


def blocks_per_rotation(geometry: Any) -> int:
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


def batch_range(geometry: Any, cells: Any, num_rotations: int) -> Tuple[int, int]:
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


def missing_engine_note(model_path: Path, cells_model: str, k: int) -> str:
    """What a ``trt-*`` Refiner says when the cells graph has no engine beside the file."""
    name = engine_path(model_path.parent / cells_model).name
    return (
        f"no TensorRT engine of the cells graph beside '{model_path.name}' ({name}; "
        f"'{refine_command(model_path.name, k)}' builds it)"
    )


def open_engine(engine: Path, input_names: Any, model_path: Path, entry: Any, spec: Any) -> Any:
    """The cells graph's engine ``engine`` on the ``trt-fp32`` backend, for the INT8 file
    ``model_path`` whose refine entry is ``entry``: built from that cells graph (its sha256), for
    this spec and these inputs; checked against this TensorRT and GPU by the backend."""
    from ..backends import open_backend

    rebuild = refine_command(model_path.name, entry.default_k)
    backend, got_spec, info = open_backend(BACKEND, engine)
    try:
        if info.get("source_onnx_sha256") != entry.cells.sha256:
            raise EdgeqError(
                f"engine '{engine.name}' was built from another cells graph (sha256 differs); rebuild "
                f"it with '{rebuild}'"
            )
        if got_spec.to_dict() != spec.to_dict():
            raise EdgeqError(
                f"engine '{engine.name}' is for another model spec than '{model_path.name}'; rebuild it "
                f"with '{rebuild}'"
            )
        backend.expect_inputs(list(input_names))
    except BaseException:
        backend.close()
        raise
    return backend
