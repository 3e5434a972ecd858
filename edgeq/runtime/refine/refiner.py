"""The refine room: one object that owns an INT8 file's float twin, its cells graph, the mode a
step runs, the counters and their description. ``Runtime``, calibrate, compare, bench and the
engine builder ask it; nothing else opens a twin or decides a mode. Torch-free, Python 3.8.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any, Deque, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError
from ..action import Action
from ..postprocess import Postprocessor
from .cells import CellPlan
from .mode import PLAIN, TWIN, Mode, Request, parse_request
from .rule import CellRule, StepRecord, refined_step
from .runner import engine_path, missing_engine_note, on_tensorrt
from .twin import RefineEntry, beside, check_kind, check_sha, read_cells_geometry, refine_entry, same_spec


def file_request(
    file_info: Dict[str, Any], where: str, request: Request, num_rotations: int
) -> Tuple[Mode, Optional[RefineEntry], str]:
    """The mode ``request`` gives on a model file (before any twin is opened), the file's checked
    refine entry, and a note for ``describe`` (empty when there is nothing to say)."""
    precision = str(file_info.get("precision", "fp32"))
    is_int8 = precision.startswith("int8")
    entry = refine_entry(file_info, where, num_rotations) if is_int8 else None
    if request.word == "off":
        return PLAIN, entry, ""
    if not is_int8:
        if request.word == "auto":
            return PLAIN, None, ""
        raise EdgeqError(
            f"refine={request.text()!r} re-scores an INT8 model with its float twin; '{where}' is {precision}"
        )
    if entry is None:
        if request.word == "auto":
            return (
                PLAIN,
                None,
                "plain INT8: the file names no float twin (calibrated with refine=0 or by an older edgeq)",
            )
        raise EdgeqError(
            f"'{where}' names no float twin (calibrated with refine=0 or by an older edgeq); re-run edgeq "
            "calibrate, or run plain INT8 with refine=0"
        )
    if request.word == "twin":
        return TWIN, entry, ""
    return entry.mode(request.word, request.k, num_rotations, where), entry, ""


class Refiner:
    """An INT8 file's re-scoring stage (or its absence: mode ``plain``)."""

    def __init__(
        self,
        model_path: Path,
        spec: Any,
        file_info: Dict[str, Any],
        main_backend: str,
        refine: Any = "auto",
        refine_backend: str = "auto",
        threads: Optional[int] = None,
        stats_window: int = 1000,
        post: Optional[Postprocessor] = None,
    ) -> None:
        """``post``: the decision rule of the caller's plain steps (its position rule), so that plain
        and refined steps decide by one rule; None: the spec's default."""
        if not isinstance(refine_backend, str):
            raise EdgeqError(
                f"refine_backend must be a backend name (str), got {type(refine_backend).__name__}"
            )
        self.model_path, self.spec, self.threads = Path(model_path), spec, threads
        self.request = parse_request(refine, spec.num_rotations)
        self.mode, self.entry, self.note = file_request(
            file_info, self.model_path.name, self.request, spec.num_rotations
        )
        self.twin: Any = None
        self.cells: Any = None
        self._cells_engine: Optional[Path] = None  # the cells graph's TensorRT engine, when used
        self.plan: Optional[CellPlan] = None
        self.rule: Optional[CellRule] = None
        self.post = post if post is not None else Postprocessor(spec)
        self._records: Deque[StepRecord] = collections.deque(maxlen=int(stats_window))
        self.last: Optional[StepRecord] = None
        if self.entry is None or self.mode is PLAIN:
            return
        if self.mode.kind == "cells" and on_tensorrt(main_backend, refine_backend):
            assert self.entry.cells is not None
            found = engine_path(self.model_path.parent / self.entry.cells.model)
            why = missing_engine_note(self.model_path, self.entry.cells.model, self.entry.default_k)
            if found.is_file():  # the cells graph's FP16 engine (edgeq build-engine --refine)
                self._cells_engine = found
            elif self.request.word == "auto":  # none: whole rotations on the twin's FP16 engine
                word = "adaptive" if self.entry.bound is not None else "fixed"
                self.mode = self.entry.mode(
                    word, self.entry.default_k, spec.num_rotations, self.model_path.name
                )
                self.note = (
                    f"{why}: whole rotations on the twin's engine; refine='cells' runs the cells on the CPU"
                )
            else:
                self.note = f"{why}: the cells run on the CPU (ONNX Runtime)"
        try:
            check_kind(self.model_path, file_info, self.model_path.name)
            self._open_twin(main_backend, refine_backend)
            if self.entry.cells is not None and self.mode.kind == "cells":
                self._open_cells(main_backend, refine_backend)
        except BaseException:
            self.close()
            raise

    # -- opening ------------------------------------------------------------------------------
    def _open_twin(self, main_backend: str, refine_backend: str) -> None:
        from .. import backends as _backends

        assert self.entry is not None
        path = beside(self.model_path, self.entry.float_model, "float twin")
        check_sha(path, self.entry.float_sha256, self.model_path.name, "float twin")
        backend = refine_backend.strip().lower()
        if backend == "auto":
            backend = "trt-fp16" if main_backend.startswith("trt-") else "auto"
        twin, twin_spec, twin_info = _backends.create(backend, path, self.threads)
        self.twin = twin
        if str(twin_info.get("precision", "fp32")) != "fp32":
            raise EdgeqError(
                f"float twin '{path.name}' is {twin_info.get('precision')}; expected an fp32 model"
            )
        check_kind(path, twin_info, path.name)
        same_spec(twin_spec, self.spec, path.name, self.model_path.name)
        twin.verify()

    def _open_cells(self, main_backend: str, refine_backend: str) -> None:
        from .runner import CellsRunner, open_engine

        assert self.entry is not None and self.entry.cells is not None
        c = self.entry.cells
        path = beside(self.model_path, c.model, "cells graph")
        check_sha(path, c.sha256, self.model_path.name, "cells graph")
        geo = read_cells_geometry(path)
        if geo.input_size != self.spec.input_size or geo.output_size != self.spec.output_size:
            raise EdgeqError(
                f"cells graph '{path.name}' is for {geo.input_size}-pixel inputs and {geo.output_size} "
                f"cells; '{self.model_path.name}' has {self.spec.input_size} and {self.spec.output_size}"
            )
        self.plan = CellPlan(geo)
        self.rule = CellRule(self.post)
        if self._cells_engine is not None:  # beside a TensorRT model: the cells graph's FP16 engine
            self.cells = open_engine(self._cells_engine, self.plan, self.model_path, self.entry, self.spec)
            return
        # ONNX Runtime unless asked: on the few small crop batches of a step it is as fast as or
        # faster than OpenVINO (AMD Zen 3, 2 threads: 2.6 vs 3-4 ms a 4 x 4 block at 2-4 blocks)
        kind = "openvino" if refine_backend == "openvino" else "ort"
        self.cells = CellsRunner(path, self.plan, kind, self.threads)

    # -- a step -------------------------------------------------------------------------------
    @property
    def uses_int8(self) -> bool:
        return self.mode.uses_int8

    def set_mode(self, mode: Mode) -> None:
        """Switch between the modes this file supports (the path choice of ``backend="auto"``)."""
        if mode.kind == "cells" and self.cells is None:
            raise EdgeqError("this Runtime has no cells graph open")
        if mode.kind != "plain" and self.twin is None:
            raise EdgeqError("this Runtime has no float twin open")
        self.mode = mode

    def _rotations_infer(self, batch: np.ndarray):  # type: ignore[no-untyped-def]
        twin = self.twin

        def run(sel: np.ndarray) -> np.ndarray:
            if getattr(twin, "any_batch", True):
                return twin.infer(np.ascontiguousarray(batch[sel]))
            return np.asarray(twin.infer(batch))[sel]  # a fixed-batch engine takes all K

        return run

    def _cells_infer(self, batch: np.ndarray):  # type: ignore[no-untyped-def]
        plan, runner = self.plan, self.cells

        def run(windows: np.ndarray) -> np.ndarray:
            return runner(plan.feeds(batch, windows))  # type: ignore[union-attr]

        return run

    def decide(
        self, batch: np.ndarray, net_int8: np.ndarray, depth: np.ndarray, previous: Optional[Action]
    ) -> Tuple[Action, np.ndarray, StepRecord]:
        """The refined decision on this step's INT8 output (mode cells or rotations)."""
        plan = self.plan
        action, coarse, rec = refined_step(
            self.post,
            self.rule,
            self.mode,
            net_int8,
            depth,
            previous,
            self._rotations_infer(batch),
            self._cells_infer(batch) if plan is not None else None,
            plan.block if plan is not None else 0,
            plan.geometry.block_cost if plan is not None else 1.0,
        )
        self.last = rec
        self._records.append(rec)
        return action, coarse, rec

    # -- figures ------------------------------------------------------------------------------
    def stats(self) -> Dict[str, Any]:
        """Mode and, over the stats window, rotations touched, blocks and float work per step."""
        recs = list(self._records)
        out: Dict[str, Any] = dict(self.mode.to_dict(), mode=self.mode.kind, steps=len(recs))
        if recs:
            rot = [len(r.rotations) for r in recs]
            out.update(
                rotations_mean=float(np.mean(rot)),
                rotations_max=int(max(rot)),
                windows_mean=float(np.mean([r.windows for r in recs])),
                float_work_mean=float(np.mean([r.float_work for r in recs])),
                float_work_max=float(max(r.float_work for r in recs)),
            )
        return out

    def reset_stats(self) -> None:
        self._records.clear()

    def describe(self) -> str:
        if self.mode.refines:
            on = self.cells.describe() if self.mode.kind == "cells" else self.twin.describe()
            return f"{self.mode.describe()}, on {on}" + (f"; {self.note}" if self.note else "")
        if self.mode.kind == "twin":
            return f"{self.mode.describe()}: {self.twin.describe()}"
        return self.note

    def close(self) -> None:
        for part in (self.twin, self.cells):
            if part is not None:
                part.close()
        self.twin = self.cells = None

    @property
    def cell_block_cost(self) -> Optional[float]:
        return self.plan.geometry.block_cost if self.plan is not None else None


__all__ = ["Refiner", "file_request", "parse_request"]
