"""The cheapest exact path on this machine: refined INT8, or the fp32 twin alone.

Both decide like the fp32 policy (the twin by definition; refined INT8 within the file's
calibrated coverage). Which one is faster depends on the machine, not on a flag: INT8 runs
~1.9x fp32 on an AMD Zen 3, ~4-10x with AMX, and no faster at all on a Zen 1 whose AVX2 runs
on 128-bit units (docs/design.md §6.6). ``Runtime(backend="auto")`` on an INT8 file with a twin
therefore measures both paths, interleaved in rounds: the INT8 pass + the re-scoring call of the
file's typical size (its calibrated mean number of cell blocks, or of rotations) + the decision
rule's own work, against the twin's pass on all rotations + a plain decision. The faster one
runs; a one-line note says which and why, e.g. ``INT8 is 0.96x fp32 on this CPU (avx2): running
the fp32 twin; decisions exact``. Timing, the record, its cache and lock are the one measurement
helper's (:mod:`edgeq.runtime.backends.measured`, as ``auto``'s backend choice): an entry that
does not pass is named in the note and measured again, a lock that cannot be had (or was
waited for) is said, a measurement taken under load or too close to call is not kept.
``refine="cells"`` / ``"twin"`` (or any other explicit mode) force a path; ``EDGEQ_AUTOTUNE=off``
keeps the file's refined mode without measuring. Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
import time
from typing import Any, Dict, Optional

import numpy as np

from ..backends import measured as _m
from ..backends.base import q_maps
from ..cpu import cpu_facts
from ..trt.cells_engine import typical_blocks
from .mode import TWIN

PATHS = ("refined", "twin")
WARMUP = 1
ROUNDS = 7
MIN_ROUNDS = 3
BUDGET_S = 6.0


def typical_size(refiner: Any) -> int:
    """How many cell blocks (cells mode) or rotations (rotations mode) a typical step re-scores:
    the file's calibrated mean, rounded up; without one, a conservative default."""
    entry, mode = refiner.entry, refiner.mode
    if mode.kind == "cells":
        return typical_blocks(entry.cells if entry is not None else None)
    mean = getattr(entry, "rotations_mean", None) if entry is not None else None
    return max(1, min(mode.k, int(math.ceil(mean)) if mean else mode.k))


def _batch(spec: Any) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.clip(
        rng.standard_normal((spec.num_rotations, 4, spec.input_size, spec.input_size)), -2.5, 2.5
    ).astype(np.float32)


def measure(backend: Any, refiner: Any) -> _m.Measurement:
    """Interleaved rounds of both paths: ({refined, twin}: Timings, {int8_ms: the INT8 pass alone}, [])."""
    spec = refiner.spec
    batch = _batch(spec)
    post = refiner.post
    depth = np.zeros(tuple(spec.heightmap_size), dtype=np.float32)
    n = typical_size(refiner)
    mode = refiner.mode
    if mode.kind == "cells":
        o, b = spec.output_size, refiner.plan.block
        rng = np.random.default_rng(1)
        windows = np.stack(
            [
                rng.integers(0, spec.num_rotations, n),
                rng.integers(0, o - b + 1, n),
                rng.integers(0, o - b + 1, n),
            ],
            axis=1,
        ).astype(np.intp)
        cells = refiner.cells

        def float_part() -> None:
            cells.infer(refiner.plan.feeds(batch, windows))
    else:
        sel = np.arange(n, dtype=np.intp)
        run = refiner._rotations_infer(batch)

        def float_part() -> None:
            run(sel)

    int8_ms = []

    def refined() -> None:
        t0 = time.perf_counter()
        out = q_maps(backend, batch)
        int8_ms.append((time.perf_counter() - t0) * 1e3)
        float_part()
        # the rule's own work (patch maxima, un-rotation, argmax on the masked maps)
        coarse8 = post.unrotate(out)
        _, best = post.best(coarse8)
        if refiner.rule is not None:
            refiner.rule.needed(coarse8, best - float(mode.bound or 0.0), np.arange(spec.num_rotations))
        post.decide(out, depth)

    def twin() -> None:
        post.decide(q_maps(refiner.twin, batch), depth)

    times = _m.interleaved([("refined", refined), ("twin", twin)], WARMUP, ROUNDS, MIN_ROUNDS, BUDGET_S)
    timed = int8_ms[WARMUP:] or int8_ms
    return times, {"int8_ms": max(float(np.median(timed)), _m.MIN_MS)}, []


def note(rec: _m.Record, cached: str = "", where: str = "") -> str:
    """The one line ``describe`` shows; ``where``: the device both paths ran on (default: this
    CPU and its int8 class)."""
    m = rec.measured
    if not where:
        _, cls, _ = cpu_facts()
        where = f"this CPU ({cls})"
    ratio = m["twin"].median_ms / max(rec.figure("int8_ms", _m.MIN_MS), _m.MIN_MS)
    figures = f"refined INT8 {m['refined'].median_ms:.1f} ms, fp32 twin {m['twin'].median_ms:.1f} ms a step"
    if rec.choice == "twin":
        text_ = f"INT8 is {ratio:.2f}x fp32 on {where}: running the fp32 twin; decisions exact ({figures})"
    else:
        text_ = f"INT8 is {ratio:.2f}x fp32 on {where}: running refined INT8 ({figures})"
    return text_ + (f"; {cached}" if cached else "")


def choose_path(backend: Any, refiner: Any, threads: Optional[int]) -> str:
    """Measure (or read back) the two exact paths, switch ``refiner`` to the faster, return the note."""
    from ..backends import autotune

    if _m.mode() == "off":
        return ""
    options: Dict[str, Any] = {"mode": refiner.mode.label, "main": backend.name, "twin": refiner.twin.name}
    key = autotune.cache_key(
        refiner.model_path, [backend.name, refiner.twin.name], threads, options, candidates=PATHS
    )
    got = _m.measured_choice(key, lambda: measure(backend, refiner))
    rec = got.record
    assert rec is not None  # both paths always run
    if got.cached:
        why = f"cached {rec.measured_at}".strip()
    else:
        why = f"not cached: {got.not_cached}" if got.not_cached else "measured now"
    if rec.choice == "twin":
        refiner.set_mode(TWIN)
    gpu = backend.name.startswith("trt-") or backend.name == "torch2trt"
    return note(rec, why + got.remarks(), "this GPU (TensorRT)" if gpu else "")
