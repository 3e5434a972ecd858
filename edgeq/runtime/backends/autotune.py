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
- **The cache**: one JSON file per key in ``$EDGEQ_CACHE/autotune`` (default
  ``$XDG_CACHE_HOME/edgeq`` or ``~/.cache/edgeq``), written atomically (:mod:`edgeq.fileio`),
  read with a size bound (:data:`MAX_BYTES`) and checked field by field; a file that is too
  large, not JSON or not a record for this key is ignored and measured again. A folder that
  cannot be written leaves the measurement uncached (said in the note), never an error.
- ``EDGEQ_AUTOTUNE``: ``on`` (default), ``off`` (rule order, nothing measured or read: the
  deterministic fallback), ``remeasure`` (measure again and replace the record).

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, choice_error, first_line
from ..cpu import cpu_facts

CACHE_ENV = "EDGEQ_CACHE"
MODE_ENV = "EDGEQ_AUTOTUNE"
MODES = ("on", "off", "remeasure")
VERSION = 1
MAX_BYTES = 64 * 1024
MEASURED = ("openvino", "ort-int8", "ort-fp32")  # CPU rows; TensorRT (GPU) keeps rule order
WARMUP = 2
ROUNDS = 7
MIN_ROUNDS = 3
BUDGET_S = 8.0
#: distributions whose version is part of the key, per backend row
LIBRARIES: Dict[str, Tuple[str, ...]] = {
    "openvino": ("openvino",),
    "ort-int8": ("onnxruntime", "onnxruntime-gpu"),
    "ort-fp32": ("onnxruntime", "onnxruntime-gpu"),
}

Create = Callable[[Any, Path, Optional[int], Dict[str, Any]], Tuple[Any, Any, Dict[str, Any]]]


def mode() -> str:
    """``EDGEQ_AUTOTUNE`` (default ``on``); a value outside :data:`MODES` is a one-line error."""
    value = os.environ.get(MODE_ENV, "on").strip().lower() or "on"
    value = {"1": "on", "true": "on", "yes": "on", "0": "off", "false": "off", "no": "off"}.get(value, value)
    if value not in MODES:
        raise choice_error(f"{MODE_ENV}", value, MODES)
    return value


def cache_root() -> Path:
    """``$EDGEQ_CACHE``, else ``$XDG_CACHE_HOME/edgeq``, else ``~/.cache/edgeq``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "edgeq"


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
    """Installed versions of the libraries behind the rows ``names`` (read from package metadata, no import)."""
    out: Dict[str, str] = {}
    for name in names:
        for dist in LIBRARIES.get(name, ()):
            v = _version(dist)
            if v is not None:
                out[dist] = v
    return out


def cache_key(model_path: Path, names: Sequence[str], threads: Optional[int], options: Dict[str, Any]) -> Dict[str, Any]:
    """What a measurement depends on (see the module docstring)."""
    from ...fileio import file_sha256
    from ...version import __version__

    cpu, cls, _ = cpu_facts()
    return {"cpu": cpu, "int8_class": cls, "cores": _cores(), "model_sha256": file_sha256(model_path),
            "libraries": library_versions(names), "edgeq": __version__, "threads": threads,
            "candidates": list(names), "options": {str(k): str(v) for k, v in sorted(options.items())}}


def _cores() -> int:
    from ..timing import available_cores

    return available_cores()


def record_path(key: Dict[str, Any]) -> Path:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    return cache_root() / "autotune" / f"{digest}.json"


def load_record(path: Path, key: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """The record at ``path`` when it is a complete record of ``key``; None otherwise (measure again)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_BYTES + 1)
    except OSError:
        return None
    if len(data) > MAX_BYTES:
        return None
    try:
        rec = json.loads(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(rec, dict) or rec.get("version") != VERSION or rec.get("key") != key:
        return None
    measured, choice = rec.get("measured"), rec.get("choice")
    if not isinstance(measured, dict) or choice not in measured or choice not in key["candidates"]:
        return None
    for name, m in measured.items():
        if name not in key["candidates"] or not isinstance(m, dict):
            return None
        if not all(isinstance(m.get(f), (int, float)) and m[f] > 0 for f in ("median_ms", "p25_ms", "p75_ms")):
            return None
    return rec


def save_record(path: Path, rec: Dict[str, Any]) -> Optional[str]:
    """Write ``rec`` atomically; the reason in one line when it could not be (never raises)."""
    from ...fileio import atomic_write_text

    try:
        atomic_write_text(path, json.dumps(rec, indent=1, sort_keys=True) + "\n")
    except (EdgeqError, OSError) as e:
        return first_line(e)
    return None


def measure(model_path: Path, infos: Sequence[Any], threads: Optional[int], options: Dict[str, Any],
            create: Create) -> Tuple[Dict[str, Dict[str, float]], List[str]]:
    """Interleaved network calls of every row that starts: ({name: {median_ms, p25_ms, p75_ms, n}}, [why not])."""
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
            built.append((info.name, backend))
            if batch is None:
                rng = np.random.default_rng(0)  # normalised RGB-D is roughly unit scale
                batch = np.clip(rng.standard_normal((spec.num_rotations, 4, spec.input_size, spec.input_size)),
                                -2.5, 2.5).astype(np.float32)
        if len(built) < 2 or batch is None:
            return {}, failed
        for _, b in built:
            for _ in range(WARMUP):
                b.infer(batch)
        times: Dict[str, List[float]] = {n: [] for n, _ in built}
        t_start = time.perf_counter()
        for rnd in range(ROUNDS):
            order = built[rnd % len(built):] + built[:rnd % len(built)]
            for name, b in order:
                t0 = time.perf_counter()
                b.infer(batch)
                times[name].append((time.perf_counter() - t0) * 1e3)
            if rnd + 1 >= MIN_ROUNDS and time.perf_counter() - t_start > BUDGET_S:
                break
    finally:
        for _, b in built:
            b.close()
    out = {}
    for name, ms in times.items():
        p25, med, p75 = np.percentile(ms, [25, 50, 75])
        out[name] = {"median_ms": float(med), "p25_ms": float(p25), "p75_ms": float(p75), "n": len(ms)}
    return out, failed


def summary(rec: Dict[str, Any]) -> str:
    """``openvino 74.9 ms (IQR 74.1-76.0) < ort-int8 82.9 ms (...)``, fastest first."""
    m = rec["measured"]
    return " < ".join(f"{n} {m[n]['median_ms']:.1f} ms (IQR {m[n]['p25_ms']:.1f}-{m[n]['p75_ms']:.1f})"
                      for n in sorted(m, key=lambda n: m[n]["median_ms"]))


def _when(rec: Dict[str, Any]) -> str:
    load = rec.get("load") or []
    return f"{rec.get('measured_at', '?')}, load {'/'.join(f'{v:.2f}' for v in load)}" if load else str(rec.get("measured_at", "?"))


def tuned_order(model_path: Path, infos: Sequence[Any], threads: Optional[int], options: Dict[str, Any],
                create: Create) -> Tuple[List[Any], str]:
    """``infos`` (auto's rule order) with its CPU rows reordered fastest first, and a one-line note
    saying how (measured now, cached, or why not measured). GPU rows keep their places."""
    infos = list(infos)
    how = mode()
    cpu_rows = [i for i in infos if i.name in MEASURED and i.available()]
    if how == "off" or len(cpu_rows) < 2:
        return infos, (f"{MODE_ENV}=off: rule order" if how == "off" and len(cpu_rows) > 1 else "")
    key = cache_key(Path(model_path), [i.name for i in cpu_rows], threads, options)
    path = record_path(key)
    rec = load_record(path, key) if how == "on" else None
    if rec is not None:
        note = f"measured fastest on this machine ({_when(rec)}): {summary(rec)}"
    else:
        measured, failed = measure(Path(model_path), cpu_rows, threads, options, create)
        if len(measured) < 2:
            return infos, "not measured: " + ("; ".join(failed) or "fewer than two CPU backends start") + "; rule order"
        rec = {"version": VERSION, "key": key, "measured": measured,
               "choice": min(measured, key=lambda n: measured[n]["median_ms"]),
               "measured_at": time.strftime("%Y-%m-%d %H:%M:%S"), "load": list(_load())}
        why = save_record(path, rec)
        note = f"measured now: {summary(rec)}" + (f" (not cached: {why})" if why else "")
    m = rec["measured"]
    ranked = sorted((i for i in cpu_rows if i.name in m), key=lambda i: m[i.name]["median_ms"])
    ranked += [i for i in cpu_rows if i.name not in m]
    slots = iter(ranked)
    return [next(slots) if i in cpu_rows else i for i in infos], note


def _load() -> Tuple[float, ...]:
    try:
        return tuple(round(v, 2) for v in os.getloadavg())
    except OSError:  # pragma: no cover (no load average on this system)
        return ()


def cached_note(model_path: Path, infos: Sequence[Any], threads: Optional[int] = None,
                options: Optional[Dict[str, Any]] = None) -> str:
    """What ``auto`` knows for this file here, without measuring (``edgeq backends --explain``)."""
    cpu_rows = [i for i in infos if i.name in MEASURED and i.available()]
    if len(cpu_rows) < 2:
        return "one CPU backend can run it here: nothing to measure"
    if mode() == "off":
        return f"{MODE_ENV}=off: rule order, nothing measured"
    key = cache_key(Path(model_path), [i.name for i in cpu_rows], threads, dict(options or {}))
    rec = load_record(record_path(key), key)
    if rec is None:
        return (f"not measured yet here: the first auto start times {', '.join(i.name for i in cpu_rows)} "
                f"(a few seconds, once) and caches it in {cache_root() / 'autotune'}")
    return f"cached measurement ({_when(rec)}): {summary(rec)} -> {rec['choice']}"


def explain_lines(model_path: Optional[Path] = None, infos: Sequence[Any] = ()) -> List[str]:
    """The CPU's int8 class and auto's measured choice, for ``edgeq backends --explain``."""
    from ..cpu import isa_line

    lines = [isa_line(),
             f"auto on CPUs: measures its CPU backends once per machine and model, cached in {cache_root() / 'autotune'} "
             f"({MODE_ENV}={mode()}; off: rule order)"]
    if model_path is not None:
        lines.append(f"auto for '{Path(model_path).name}': {cached_note(Path(model_path), infos)}")
    return lines


__all__ = ["CACHE_ENV", "MODE_ENV", "cache_key", "cache_root", "cached_note", "explain_lines", "load_record",
           "measure", "mode", "record_path", "save_record", "tuned_order"]
