"""The cheapest exact path on this machine: refined INT8, or the fp32 twin alone.

Both decide like the fp32 policy (the twin by definition; refined INT8 within the file's
calibrated coverage). Which one is faster depends on the machine, not on a flag: INT8 runs
~1.9x fp32 on an AMD Zen 3, ~4-10x with AMX, and no faster at all on a Zen 1 whose AVX2 runs
on 128-bit units (docs/design.md §6.6). ``Runtime(backend="auto")`` on an INT8 file with a twin
therefore measures both paths, interleaved in rounds: the INT8 pass + the re-scoring call of the
file's typical size (its calibrated mean number of cell blocks, or of rotations) + the decision
rule's own work, against the twin's pass on all rotations + a plain decision. The faster one
runs; a one-line note says which and why, e.g. ``INT8 is 0.96x fp32 on this CPU (avx2): running
the fp32 twin; decisions exact``. The measurement is kept in the autotune cache (same key rules,
lock, and the same refusal to cache a measurement taken under load or too close to call).
``refine="cells"`` / ``"twin"`` (or any other explicit mode) force a path; ``EDGEQ_AUTOTUNE=off``
keeps the file's refined mode without measuring. Torch-free, Python 3.8.
"""

from __future__ import annotations

import datetime
import math
import os
import time
from typing import Any, Dict, List, Optional

import numpy as np

from ...errors import EdgeqError, first_line
from ..backends.autotune import MAX_MS, MIN_MS, TIMES  # one timing schema for both caches
from ..cpu import cpu_facts
from ..records import array, integer, json_value, mapping, number, obj, read_record, text
from .mode import TWIN
from .runner import typical_blocks

PATHS = ("refined", "twin")
WARMUP = 1
ROUNDS = 7
MIN_ROUNDS = 3
BUDGET_S = 6.0
RECORD = obj(
    {
        "version": integer(1, 1),
        "key": json_value(10_000),
        "measured": mapping(TIMES, max_len=2, min_len=2, key_schema=text(16, PATHS)),
        "choice": text(16, PATHS),
        "int8_ms": number(MIN_MS, MAX_MS),
        "measured_at": text(64),
        "load": array(number(0.0, 1e6), max_len=3),
    },
    optional=("measured_at", "load"),
)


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


def measure(backend: Any, refiner: Any) -> Dict[str, Any]:
    """Interleaved rounds of both paths: {refined: times, twin: times}, and the INT8 pass alone."""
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

        def float_part() -> None:
            refiner.cells(refiner.plan.feeds(batch, windows))
    else:
        sel = np.arange(n, dtype=np.intp)
        run = refiner._rotations_infer(batch)

        def float_part() -> None:
            run(sel)

    net8 = np.asarray(backend.infer(batch), dtype=np.float32)
    times: Dict[str, List[float]] = {"refined": [], "twin": [], "int8": []}

    def refined() -> None:
        t0 = time.perf_counter()
        out = backend.infer(batch)
        times["int8"].append((time.perf_counter() - t0) * 1e3)
        float_part()
        # the rule's own work (patch maxima, un-rotation, argmax on the masked maps)
        coarse8 = post.unrotate(out)
        _, best = post.best(coarse8)
        if refiner.rule is not None:
            refiner.rule.needed(coarse8, best - float(mode.bound or 0.0), np.arange(spec.num_rotations))
        post.decide(out, depth)

    def twin() -> None:
        out = refiner.twin.infer(batch)
        post.decide(out, depth)

    paths = [("refined", refined), ("twin", twin)]
    for _, fn in paths:
        for _ in range(WARMUP):
            fn()
    times["int8"].clear()
    del net8
    start = time.perf_counter()
    for rnd in range(ROUNDS):
        for name, fn in paths if rnd % 2 == 0 else paths[::-1]:
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
        if rnd + 1 >= MIN_ROUNDS and time.perf_counter() - start > BUDGET_S:
            break
    out: Dict[str, Any] = {}
    for name in PATHS:
        p25, med, p75 = np.percentile(times[name], [25, 50, 75])
        out[name] = {
            "median_ms": float(med),
            "p25_ms": float(p25),
            "p75_ms": float(p75),
            "n": len(times[name]),
        }
    return {"measured": out, "int8_ms": float(np.median(times["int8"]))}


def decide(measured: Dict[str, Any]) -> str:
    m = measured["measured"]
    return "twin" if m["twin"]["median_ms"] < m["refined"]["median_ms"] else "refined"


def note(rec: Dict[str, Any], cached: str = "", where: str = "") -> str:
    """The one line ``describe`` shows; ``where``: the device both paths ran on (default: this
    CPU and its int8 class)."""
    m = rec["measured"]
    if not where:
        _, cls, _ = cpu_facts()
        where = f"this CPU ({cls})"
    ratio = m["twin"]["median_ms"] / max(rec["int8_ms"], MIN_MS)
    figures = (
        f"refined INT8 {m['refined']['median_ms']:.1f} ms, fp32 twin {m['twin']['median_ms']:.1f} ms a step"
    )
    if rec["choice"] == "twin":
        text_ = f"INT8 is {ratio:.2f}x fp32 on {where}: running the fp32 twin; decisions exact ({figures})"
    else:
        text_ = f"INT8 is {ratio:.2f}x fp32 on {where}: running refined INT8 ({figures})"
    return text_ + (f"; {cached}" if cached else "")


def choose_path(backend: Any, refiner: Any, threads: Optional[int]) -> str:
    """Measure (or read back) the two exact paths, switch ``refiner`` to the faster, return the note."""
    from ..backends import autotune

    if autotune.mode() == "off":
        return ""
    key = autotune.cache_key(
        refiner.model_path,
        ["path:" + backend.name, "path:" + refiner.twin.name],
        threads,
        {"mode": refiner.mode.label, "twin": refiner.twin.name},
    )
    path = autotune.record_path(key)
    if path is not None:
        path = path.with_name("path-" + path.name)
    rec = None
    why = ""
    if path is not None and autotune.mode() != "remeasure" and os.path.lexists(str(path)):
        try:
            rec = read_record(path, RECORD, f"path cache entry '{path.name}'", 64 * 1024)
            if rec["key"] != key or rec["choice"] != decide(rec):
                rec, why = (
                    None,
                    f"path cache entry '{path.name}' is not a record of this file; measured again",
                )
        except EdgeqError as e:
            rec, why = None, f"{first_line(e, limit=120)}; measured again"
    if rec is None:
        with autotune.measuring_lock(path) as held:
            if held and path is not None and os.path.lexists(str(path)) and autotune.mode() != "remeasure":
                try:
                    rec = read_record(path, RECORD, f"path cache entry '{path.name}'", 64 * 1024)
                    rec = rec if rec["key"] == key and rec["choice"] == decide(rec) else None
                except EdgeqError:
                    rec = None
            if rec is None:
                load = tuple(os.getloadavg()) if hasattr(os, "getloadavg") else ()
                rec = dict(
                    measure(backend, refiner),
                    version=1,
                    key=key,
                    load=list(load),
                    measured_at=datetime.datetime.now().isoformat(timespec="seconds"),
                )
                rec["choice"] = decide(rec)
                not_kept = autotune.why_not_cached(rec["measured"], load, autotune._cores())
                if not_kept:
                    why = "not cached: " + not_kept
                else:
                    failed = autotune.save_record(path, rec)
                    why = f"not cached: {failed}" if failed else "measured now"
            else:
                why = "measured by another start"
    else:
        why = why or f"cached {rec.get('measured_at', '')}".strip()
    if rec["choice"] == "twin":
        refiner.set_mode(TWIN)
    gpu = backend.name.startswith("trt-") or backend.name == "torch2trt"
    return note(rec, why, "this GPU (TensorRT)" if gpu else "")
