"""The measured ``auto``: which CPU backend is fastest for this model on this machine, measured once.

Which of OpenVINO and ONNX Runtime runs a file fastest depends on the CPU's int8 class
(:mod:`edgeq.runtime.cpu`), its cores and the library versions, not on a rule (docs/benchmarking.md,
"CPU classes"). Like TensorRT's timing cache, ``auto`` measures its CPU candidates the first time
it starts on a (machine, model) pair and keeps the result; later starts read it (no backend is
built to measure, a few milliseconds).

- **What is measured**: every CPU row of ``auto``'s order for the file (``openvino``,
  ``ort-int8`` / ``ort-fp32``) that starts here, built with the caller's threads and options,
  one network call on a full ``(K, 4, R, R)`` batch each, interleaved in rounds (order rotated),
  :data:`WARMUP` untimed calls first, :data:`ROUNDS` rounds or :data:`BUDGET_S` seconds; the
  fastest median wins. GPU rows (TensorRT) keep their place before the CPU rows: when one starts
  it is used, as before. Fewer than two CPU rows that start: nothing to measure, rule order.
- **The key**: CPU model, int8 class, the model file's SHA-256, the libraries' versions, edgeq's
  version, threads, candidates and options. Any change is another key, so another measurement.
- **Timing, the record, the cache, its one lock, what is kept**: :mod:`.measured`, the helper the
  refine path choice uses too (``EDGEQ_CACHE``, ``EDGEQ_AUTOTUNE``).
- A row that fails to start (its library missing, or raising on import, a model it cannot
  compile) is left out of the measurement with its reason.

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ..cpu import cpu_facts
from . import measured as _m
from .measured import MODE_ENV, Record, Timings, mode

MEASURED = ("openvino", "ort-int8", "ort-fp32")  # CPU rows; TensorRT (GPU) keeps rule order
WARMUP = 2
ROUNDS = 7
MIN_ROUNDS = 3
BUDGET_S = 8.0
#: distributions whose version is part of the key, per backend row
LIBRARIES: Dict[str, Tuple[str, ...]] = {
    "openvino": ("openvino",),
    "openvino-bf16": ("openvino",),
    "ort-int8": ("onnxruntime", "onnxruntime-gpu"),
    "ort-fp32": ("onnxruntime", "onnxruntime-gpu"),
}

Create = Callable[[Any, Path, Optional[int], Dict[str, Any]], Tuple[Any, Any, Dict[str, Any]]]


def _version(dist: str) -> Optional[str]:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover (Python < 3.8)
        return None
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def library_versions(names: Sequence[str]) -> Dict[str, str]:
    """Installed versions of the libraries behind the rows ``names`` (read from package metadata, no
    import)."""
    out: Dict[str, str] = {}
    for name in names:
        for dist in LIBRARIES.get(name, ()):
            v = _version(dist)
            if v is not None:
                out[dist] = v
    return out


def cache_key(
    model_path: Path,
    names: Sequence[str],
    threads: Optional[int],
    options: Dict[str, Any],
    candidates: Optional[Sequence[str]] = None,
) -> Dict[str, Any]:
    """What a measurement depends on (see the module docstring); ``names``: the backend rows that
    run (their libraries' versions), ``candidates``: what is measured (default: those rows)."""
    from ...fileio import file_sha256
    from ...version import __version__

    cpu, cls, _ = cpu_facts()
    return {
        "cpu": cpu,
        "int8_class": cls,
        "cores": _m.cores(),
        "model_sha256": file_sha256(model_path),
        "libraries": library_versions(names),
        "edgeq": __version__,
        "threads": threads,
        "candidates": list(candidates if candidates is not None else names),
        "options": {str(k): str(v) for k, v in sorted(options.items())},
    }


def measure(
    model_path: Path, infos: Sequence[Any], threads: Optional[int], options: Dict[str, Any], create: Create
) -> Tuple[Dict[str, Timings], List[str]]:
    """Interleaved network calls of every row that starts: ({name: Timings}, [why not])."""
    built: List[Tuple[str, Any]] = []
    failed: List[str] = []
    batch: Optional[np.ndarray] = None
    try:
        for info in infos:
            try:
                backend, spec, _ = create(info, model_path, threads, options)
            except EdgeqError as e:
                failed.append(f"{info.name} ({first_line(e, limit=160)})")
                continue
            except Exception as e:  # noqa: BLE001 - a library raising on import (OpenVINO's RuntimeError ...)
                failed.append(
                    f"{info.name} (failed to start: {type(e).__name__}: {first_line(e, limit=140)})"
                )
                continue
            built.append((info.name, backend))
            if batch is None:
                rng = np.random.default_rng(0)  # normalised RGB-D is roughly unit scale
                batch = np.clip(
                    rng.standard_normal((spec.num_rotations, 4, spec.input_size, spec.input_size)), -2.5, 2.5
                ).astype(np.float32)
        if len(built) < 2 or batch is None:
            return {}, failed
        x = batch
        calls = [(name, (lambda b=b: b.infer({b.input_name: x}))) for name, b in built]
        return _m.interleaved(calls, WARMUP, ROUNDS, MIN_ROUNDS, BUDGET_S), failed
    finally:
        for _, b in built:
            b.close()


def tuned_order(
    model_path: Path, infos: Sequence[Any], threads: Optional[int], options: Dict[str, Any], create: Create
) -> Tuple[List[Any], str]:
    """``infos`` (auto's rule order) with its CPU rows reordered fastest first, and a one-line note
    saying how (measured now, cached, or why not measured). GPU rows keep their places."""
    infos = list(infos)
    how = mode()
    cpu_rows = [i for i in infos if i.name in MEASURED and i.available()]
    if how == "off" or len(cpu_rows) < 2:
        return infos, (f"{MODE_ENV}=off: rule order" if how == "off" and len(cpu_rows) > 1 else "")
    key = cache_key(Path(model_path), [i.name for i in cpu_rows], threads, options)

    def run() -> _m.Measurement:
        times, failed = measure(Path(model_path), cpu_rows, threads, options, create)
        return times, {}, failed

    got = _m.measured_choice(key, run)
    rec = got.record
    if rec is None:
        return infos, (
            "not measured: "
            + ("; ".join(got.failed) or "fewer than two CPU backends start")
            + "; rule order"
            + got.remarks()
        )
    if got.cached:
        note = f"measured fastest on this machine ({rec.when()}): {rec.summary()}"
    else:
        skipped = f"; skipped {'; '.join(got.failed)}" if got.failed else ""
        not_cached = f" (not cached: {got.not_cached})" if got.not_cached else ""
        note = f"measured now: {rec.summary()}{not_cached}{skipped}"
    m = rec.measured
    ranked = sorted((i for i in cpu_rows if i.name in m), key=lambda i: m[i.name].median_ms)
    ranked += [i for i in cpu_rows if i.name not in m]
    slots = iter(ranked)
    return [next(slots) if i in cpu_rows else i for i in infos], note + got.remarks()


def load_record(path: Optional[Path], key: Dict[str, Any]) -> Optional[Record]:
    """The record at ``path`` when it is a complete record of ``key``; None otherwise (measure again)."""
    if path is None:
        return None
    try:
        return _m.decode_record(path, key)
    except EdgeqError:
        return None


def cached_note(
    model_path: Path,
    infos: Sequence[Any],
    threads: Optional[int] = None,
    options: Optional[Dict[str, Any]] = None,
) -> str:
    """What ``auto`` knows for this file here, without measuring (``edgeq backends --explain``)."""
    cpu_rows = [i for i in infos if i.name in MEASURED and i.available()]
    if len(cpu_rows) < 2:
        return "one CPU backend can run it here: nothing to measure"
    if mode() == "off":
        return f"{MODE_ENV}=off: rule order, nothing measured"
    key = cache_key(Path(model_path), [i.name for i in cpu_rows], threads, dict(options or {}))
    rec = load_record(_m.record_path(key), key)
    if rec is None:
        return (
            f"not measured yet here: the first auto start times {', '.join(i.name for i in cpu_rows)} "
            f"(a few seconds, once) and caches it in {_m.where()}"
        )
    return f"cached measurement ({rec.when()}): {rec.summary()} -> {rec.choice}"


def explain_lines(model_path: Optional[Path] = None, infos: Sequence[Any] = ()) -> List[str]:
    """The CPU's int8 class and auto's measured choice, for ``edgeq backends --explain``."""
    from ..cpu import isa_line

    lines = [
        isa_line(),
        f"auto on CPUs: measures its CPU backends once per machine and model, cached in {_m.where()} "
        f"({MODE_ENV}={mode()}; off: rule order)",
    ]
    if model_path is not None:
        lines.append(f"auto for '{Path(model_path).name}': {cached_note(Path(model_path), infos)}")
    return lines


__all__ = [
    "cache_key",
    "cached_note",
    "explain_lines",
    "load_record",
    "measure",
    "tuned_order",
]
