"""The refine room: one object that owns an INT8 file's float twin, its cells graph, the mode a
step runs (decided by :func:`.mode.resolve`, with its reason), the counters and their
description; and the path choice of ``backend="auto"`` between refined INT8 and the fp32 twin
alone (:func:`choose_path`, docs/design.md §6.6). ``Runtime``, calibrate, compare, bench and the
engine builder ask it; nothing else opens a twin or decides a mode. Torch-free, Python 3.8.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Deque, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..action import Action
from ..backends import measured as _m
from ..backends.base import q_maps
from ..cpu import cpu_facts
from ..postprocess import Postprocessor
from ..trt.cells_engine import engine_path, missing_engine_note, on_tensorrt, typical_blocks
from .cells import CellPlan
from .mode import TWIN, Capabilities, Mode, ModelFile, Request, Resolution, parse_request, resolve
from .rule import CellRule, FloatSide, StepInput, StepRecord, refined_step
from .twin import FileSet, RefineRecord, check_kind, open_file_set, refine_record, same_spec


def _file(
    file_info: Dict[str, Any], where: str, num_rotations: int
) -> Tuple[ModelFile, Optional[RefineRecord]]:
    """What :func:`.mode.resolve` needs of a model file's ``edgeq.info``, and its checked refine
    record (None for a file without one)."""
    file = ModelFile(where, num_rotations, str(file_info.get("precision", "fp32")))
    record = refine_record(file_info, where, num_rotations) if "refine" in file_info else None
    if record is not None and record.draft:
        return ModelFile(where, num_rotations, file.precision, draft=True), record
    return file, record if file.int8 else None  # an fp32 file's record counts only as a draft's


def file_request(
    file_info: Dict[str, Any], where: str, request: Request, num_rotations: int
) -> Tuple[Mode, Optional[RefineRecord], str]:
    """The mode ``request`` gives on a model file before any twin is opened (no backend's say,
    nothing measured), the file's checked refine record and the reason (:func:`.mode.resolve`)."""
    file, record = _file(file_info, where, num_rotations)
    res = resolve(request, record, file)
    return res.mode, record, res.reason


@dataclass(frozen=True)
class RefineOptions:
    """How a :class:`Refiner` opens: the user's ``refine`` (parsed once, :func:`.mode.parse_request`),
    the twin's backend (``auto``: TensorRT FP16 beside a TensorRT INT8 model, else the fastest fp32
    backend here), threads, the stats window, and ``post``: the decision rule of the caller's plain
    steps (its position rule), so that plain and refined steps decide by one rule."""

    refine: Any = "auto"
    refine_backend: str = "auto"
    threads: Optional[int] = None
    stats_window: int = 1000
    post: Optional[Postprocessor] = None


class Refiner:
    """An INT8 file's re-scoring stage (or its absence: mode ``plain``)."""

    def __init__(
        self,
        model_path: Path,
        spec: Any,
        file_info: Dict[str, Any],
        main_backend: str,
        options: RefineOptions = RefineOptions(),
    ) -> None:
        if not isinstance(options.refine_backend, str):
            raise EdgeqError(
                f"refine_backend must be a backend name (str), got {type(options.refine_backend).__name__}"
            )
        self.model_path, self.spec, self.threads = Path(model_path), spec, options.threads
        self.request = parse_request(options.refine)
        self.file, self.entry = _file(file_info, self.model_path.name, spec.num_rotations)
        self.twin: Any = None
        self.cells: Any = None
        self.plan: Optional[CellPlan] = None
        self.rule: Optional[CellRule] = None
        self.post = options.post if options.post is not None else Postprocessor(spec)
        self._records: Deque[StepRecord] = collections.deque(maxlen=int(options.stats_window))
        self.last: Optional[StepRecord] = None
        backend = options.refine_backend.strip().lower()
        self.caps, cells_engine = Capabilities(), None
        if self.entry is not None and self.entry.cells is not None and on_tensorrt(main_backend, backend):
            found = engine_path(self.model_path.parent / self.entry.cells.model)
            hint = missing_engine_note(self.model_path, self.entry.cells.model, self.entry.default_k)
            self.caps = Capabilities(tensorrt=True, cells_engine=found.is_file(), engine_hint=hint)
            cells_engine = found if found.is_file() else None
        self.resolution = resolve(self.request, self.entry, self.file, self.caps)
        if self.entry is None or self.mode.kind == "plain":
            return
        try:
            check_kind(self.model_path, file_info, self.model_path.name)
            files = open_file_set(self.model_path, file_info, spec, with_cells=self.mode.kind == "cells")
            self._open_twin(files, main_backend, backend)
            if files.cells is not None:
                self._open_cells(files, backend, cells_engine)
        except BaseException:
            self.close()
            raise

    @property
    def mode(self) -> Mode:
        return self.resolution.mode

    @property
    def reason(self) -> str:
        """Why this mode runs (a short sentence; empty for a plain fp32 file)."""
        return self.resolution.reason

    @property
    def note(self) -> str:
        """The reason where it is a caveat (the mode or where it runs is not what was asked)."""
        return self.resolution.reason if self.resolution.caveat else ""

    # -- opening ------------------------------------------------------------------------------
    def _open_twin(self, files: FileSet, main_backend: str, backend: str) -> None:
        from .. import backends as _backends

        if backend == "auto":
            backend = "trt-fp16" if main_backend.startswith("trt-") else "auto"
        twin, twin_spec, twin_info = _backends.open_backend(backend, files.twin, self.threads)
        self.twin = twin
        if str(twin_info.get("precision", "fp32")) != "fp32":
            raise EdgeqError(
                f"float twin '{files.twin.name}' is {twin_info.get('precision')}; expected an fp32 model"
            )
        check_kind(files.twin, twin_info, files.twin.name)
        same_spec(twin_spec, self.spec, files.twin.name, self.model_path.name, self.file.draft)
        twin.verify()

    def _open_cells(self, files: FileSet, backend: str, cells_engine: Optional[Path]) -> None:
        from .. import backends as _backends
        from ..trt.cells_engine import open_engine

        assert files.cells is not None and files.geometry is not None
        self.plan = CellPlan(files.geometry)
        self.rule = CellRule(self.post)
        if cells_engine is not None:  # beside a TensorRT model: the cells graph's FP16 engine
            names = self.plan.input_names()
            self.cells = open_engine(cells_engine, names, self.model_path, self.entry, self.spec)
        else:
            # ONNX Runtime unless asked: on the few small crop batches of a step it is as fast as or
            # faster than OpenVINO (AMD Zen 3, 2 threads: 2.6 vs 3-4 ms a 4 x 4 block at 2-4 blocks)
            kind, opts = ("openvino", {}) if backend == "openvino" else ("ort-fp32", {"cpu_only": True})
            self.cells, _, _ = _backends.open_backend(kind, files.cells, self.threads, **opts)
            self.cells.expect_inputs(self.plan.input_names())
        self._probe_cells(files.cells.name)

    def _probe_cells(self, name: str) -> None:
        """One block through the opened cells graph: a graph that does not run on the feeds its
        recorded geometry makes is refused now, in one line, not at the first step."""
        g = self.plan.geometry  # type: ignore[union-attr]
        batch = np.zeros((self.spec.num_rotations, g.layers[0].c_in, g.input_size, g.input_size), np.float32)
        try:
            out = self._cells_infer(batch)(np.zeros((1, 3), dtype=np.intp))
        except Exception as e:  # the backend's own exception types
            raise EdgeqError(
                f"cells graph '{name}' does not run on the inputs its recorded geometry makes: "
                f"{first_line(e)}"
            ) from None
        want = (1, 2, g.block, g.block)
        if out.shape != want:
            raise EdgeqError(
                f"cells graph '{name}' returns {out.shape} for one block; its geometry needs {want}"
            )

    # -- a step -------------------------------------------------------------------------------
    @property
    def uses_int8(self) -> bool:
        return self.mode.uses_int8

    def set_mode(self, mode: Mode) -> None:
        """Switch to another mode this file's open parts serve: ``TWIN`` from the path choice (the
        mode and its reason then come from :func:`.mode.resolve`), or a mode a fidelity report judges."""
        if mode.kind == "cells" and self.cells is None:
            raise EdgeqError("this Runtime has no cells graph open")
        if mode.kind != "plain" and self.twin is None:
            raise EdgeqError("this Runtime has no float twin open")
        if mode == TWIN and not self.request.forced:
            self.resolution = resolve(self.request, self.entry, self.file, self.caps, measured="twin")
        elif mode != self.mode:
            self.resolution = Resolution(mode, f"{mode.label}: set by the caller")

    def _rotations_infer(self, batch: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        twin = self.twin

        def run(sel: np.ndarray) -> np.ndarray:
            if getattr(twin, "any_batch", True):
                return q_maps(twin, np.ascontiguousarray(batch[sel]))
            return q_maps(twin, batch)[sel]  # a fixed-batch engine takes all K

        return run

    def _cells_infer(self, batch: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        plan, runner = self.plan, self.cells

        def run(windows: np.ndarray) -> np.ndarray:
            return runner.infer(plan.feeds(batch, windows))[runner.output_name]  # type: ignore[union-attr]

        return run

    def decide(
        self, batch: np.ndarray, net_int8: np.ndarray, depth: np.ndarray, previous: Optional[Action]
    ) -> Tuple[Action, np.ndarray, StepRecord]:
        """The refined decision on this step's INT8 output (mode cells or rotations)."""
        plan = self.plan
        side = FloatSide(
            self._rotations_infer(batch),
            self._cells_infer(batch) if plan is not None else None,
            self.rule,
            plan.block if plan is not None else 0,
            plan.geometry.block_cost if plan is not None else 1.0,
        )
        action, coarse, rec = refined_step(self.post, self.mode, StepInput(net_int8, depth, previous), side)
        self.last = rec
        self._records.append(rec)
        return action, coarse, rec

    # -- figures ------------------------------------------------------------------------------
    def stats(self) -> Dict[str, Any]:
        """Mode and, over the stats window, rotations touched, blocks and float work per step."""
        recs = list(self._records)
        out: Dict[str, Any] = dict(
            self.mode.to_dict(), mode=self.mode.kind, steps=len(recs), reason=self.reason
        )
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
        """The mode, where its float side runs, and why this mode (the resolution's reason)."""
        why = f" ({self.reason})" if self.reason else ""
        if self.mode.refines:
            on = self.cells.describe() if self.mode.kind == "cells" else self.twin.describe()
            return f"{self.mode.describe()}, on {on}{why}"
        if self.mode.kind == "twin":
            return f"{self.mode.describe()}: {self.twin.describe()}{why}"
        return self.reason

    def close(self) -> None:
        for part in (self.twin, self.cells):
            if part is not None:
                part.close()
        self.twin = self.cells = None


# -- the path choice: refined INT8, the fp32 twin alone or the draft, measured on this machine ------
PATHS = ("refined", "twin")
DRAFT_PATH = "draft"  # a third candidate where the policy's draft lies beside the INT8 file
WARMUP = 1
ROUNDS = 7
MIN_ROUNDS = 3
BUDGET_S = 6.0


@dataclass
class Proposer:
    """A proposer opened beside a Runtime's own: its file, backend, Refiner, spec and ``edgeq.info``
    (the draft of :func:`choose_path`'s third path)."""

    path: Path
    backend: Any
    refiner: Refiner
    spec: Any
    info: Dict[str, Any]

    def close(self) -> None:
        self.backend.close()
        self.refiner.close()


def _refined_call(
    backend: Any, refiner: Refiner, batch: np.ndarray, int8_ms: Optional[list] = None
) -> Callable[[], None]:
    """One refined step's work on ``batch``: the proposer's pass + the re-scoring call of the
    file's typical size (its calibrated mean number of cell blocks; in the rotations mode, k
    rotations) + the rule's own work (patch maxima, un-rotation, argmax on the masked maps)."""
    spec, post, mode = refiner.spec, refiner.post, refiner.mode
    depth = np.zeros(tuple(spec.heightmap_size), dtype=np.float32)
    if mode.kind == "cells":
        assert refiner.entry is not None and refiner.plan is not None
        n, top = typical_blocks(refiner.entry.cells), spec.output_size - refiner.plan.block + 1
        rng = np.random.default_rng(1)
        picks = np.stack(
            [rng.integers(0, spec.num_rotations, n), rng.integers(0, top, n), rng.integers(0, top, n)], axis=1
        ).astype(np.intp)  # (n, 3) windows
        float_part = refiner._cells_infer(batch)
    else:
        picks = np.arange(mode.k, dtype=np.intp)  # rotations
        float_part = refiner._rotations_infer(batch)

    def run() -> None:
        t0 = time.perf_counter()
        out = q_maps(backend, batch)
        if int8_ms is not None:
            int8_ms.append((time.perf_counter() - t0) * 1e3)
        float_part(picks)
        coarse8 = post.unrotate(out)
        _, best = post.best(coarse8)
        if refiner.rule is not None:
            refiner.rule.needed(coarse8, best - float(mode.bound or 0.0), np.arange(spec.num_rotations))
        post.decide(out, depth)

    return run


def measure(backend: Any, refiner: Refiner, draft: Optional[Proposer] = None) -> _m.Measurement:
    """Interleaved rounds of the exact paths: refined INT8 (:func:`_refined_call`), the twin on all
    rotations + a plain decision, and (``draft``) the draft's refined step. Returns ({refined,
    twin[, draft]}: Timings, {int8_ms: the INT8 pass alone}, [])."""
    spec, post = refiner.spec, refiner.post
    rng = np.random.default_rng(0)
    shape = (spec.num_rotations, 4, spec.input_size, spec.input_size)
    batch = np.clip(rng.standard_normal(shape), -2.5, 2.5).astype(np.float32)
    depth = np.zeros(tuple(spec.heightmap_size), dtype=np.float32)
    int8_ms: list = []

    def twin() -> None:
        post.decide(q_maps(refiner.twin, batch), depth)

    calls = [("refined", _refined_call(backend, refiner, batch, int8_ms)), ("twin", twin)]
    if draft is not None:
        calls.append((DRAFT_PATH, _refined_call(draft.backend, draft.refiner, batch)))
    times = _m.interleaved(calls, WARMUP, ROUNDS, MIN_ROUNDS, BUDGET_S)
    timed = int8_ms[WARMUP:] or int8_ms
    return times, {"int8_ms": max(float(np.median(timed)), _m.MIN_MS)}, []


def path_note(rec: _m.Record, cached: str = "", where: str = "", draft_file: bool = False) -> str:
    """The one line ``describe`` shows, e.g. ``INT8 is 0.96x fp32 on this CPU (avx2): running the
    fp32 twin; decisions exact``; ``where``: the device both paths ran on (default: this CPU and
    its int8 class); ``draft_file``: the Runtime's own file is a draft (its refined step is the
    draft's)."""
    m = rec.measured
    if not where:
        _, cls, _ = cpu_facts()
        where = f"this CPU ({cls})"
    ratio = m["twin"].median_ms / max(rec.figure("int8_ms", _m.MIN_MS), _m.MIN_MS)
    if draft_file:
        figures = (
            f"draft + cells {m['refined'].median_ms:.1f} ms, fp32 twin {m['twin'].median_ms:.1f} ms a step"
        )
        choice = "the fp32 twin; decisions exact" if rec.choice == "twin" else "the draft; decisions exact"
        return f"on {where}: running {choice} ({figures})" + (f"; {cached}" if cached else "")
    figures = f"refined INT8 {m['refined'].median_ms:.1f} ms, fp32 twin {m['twin'].median_ms:.1f} ms"
    if DRAFT_PATH in m:
        figures += f", draft {m[DRAFT_PATH].median_ms:.1f} ms"
    figures += " a step"
    if rec.choice == "twin":
        text = f"INT8 is {ratio:.2f}x fp32 on {where}: running the fp32 twin; decisions exact ({figures})"
    elif rec.choice == DRAFT_PATH:
        text = f"INT8 is {ratio:.2f}x fp32 on {where}: running the draft; decisions exact ({figures})"
    else:
        text = f"INT8 is {ratio:.2f}x fp32 on {where}: running refined INT8 ({figures})"
    return text + (f"; {cached}" if cached else "")


def choose_path(
    backend: Any, refiner: Refiner, threads: Optional[int], draft: Optional[Proposer] = None
) -> Tuple[str, str]:
    """Measure (or read back, :func:`~edgeq.runtime.backends.measured.measured_choice`) the exact
    paths, switch ``refiner`` to the twin where it is the fastest, return (the note, the choice:
    one of :data:`PATHS` or :data:`DRAFT_PATH`, which the caller then runs); ("", "refined") with
    ``EDGEQ_AUTOTUNE=off``."""
    from ..backends import autotune

    if _m.mode() == "off":
        return "", "refined"
    options: Dict[str, Any] = {"mode": refiner.mode.label, "main": backend.name, "twin": refiner.twin.name}
    names = [backend.name, refiner.twin.name]
    candidates = PATHS
    if draft is not None:
        options.update(draft=draft.path.name, draft_backend=draft.backend.name)
        names.append(draft.backend.name)
        candidates = PATHS + (DRAFT_PATH,)
    key = autotune.cache_key(refiner.model_path, names, threads, options, candidates=candidates)
    got = _m.measured_choice(
        key,
        (lambda: measure(backend, refiner)) if draft is None else (lambda: measure(backend, refiner, draft)),
    )
    rec = got.record
    assert rec is not None  # every path always runs
    if got.cached:
        why = f"cached {rec.measured_at}".strip()
    else:
        why = f"not cached: {got.not_cached}" if got.not_cached else "measured now"
    if rec.choice == "twin":
        refiner.set_mode(TWIN)
    gpu = backend.name.startswith("trt-") or backend.name == "torch2trt"
    where = "this GPU (TensorRT)" if gpu else ""
    return path_note(rec, why + got.remarks(), where, refiner.file.draft), rec.choice
