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
  ``$XDG_CACHE_HOME/edgeq`` or ``~/.cache/edgeq``; none when no home folder can be found, e.g.
  HOME unset for a service account without a passwd entry: then nothing is cached), written
  atomically (:mod:`edgeq.fileio`), read back by the one record reader
  (:func:`edgeq.runtime.records.read_record`: a regular file only, never a FIFO waited on, at
  most :data:`MAX_BYTES`, nesting bounded, :data:`RECORD`'s types and ranges). An entry that
  does not pass is ignored, said in one line in the note, and measured again.
- **One measurement at a time**: measure-and-write runs under an exclusive ``fcntl.flock`` on a
  lock file beside the entry (waited on at most :data:`LOCK_WAIT_S`); a start that waited reads
  what the other one cached instead of measuring at half speed beside it.
- **Only quiet, decisive measurements are kept**: not cached (said in the note, measured again
  at the next start) when the 1-minute load average before measuring was above
  :data:`BUSY_LOAD` per usable core, or when the winner's spread overlaps the runner-up's
  (its p75 at or above the other's p25). The choice is still used for this run.
- A row that fails to start (its library missing, or raising on import, a model it cannot
  compile) is left out of the measurement with its reason.
- ``EDGEQ_AUTOTUNE``: ``on`` (default), ``off`` (rule order, nothing measured or read: the
  deterministic fallback), ``remeasure`` (measure again and replace the record).

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, choice_error, first_line
from ..cpu import cpu_facts
from ..records import array, integer, json_value, mapping, number, obj, read_record, text

try:  # POSIX; elsewhere measurements are not serialised
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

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
LOCK_WAIT_S = 60.0  # longest wait for another start's measurement (a few builds + BUDGET_S)
BUSY_LOAD = 0.5  # 1-minute load average per usable core above which a measurement is not cached
MIN_MS, MAX_MS = 1e-3, 1e6  # a network call on a full batch: above 1 us, below 1000 s
#: What a cache entry must hold (read back by :func:`edgeq.runtime.records.read_record`).
TIMES = obj(
    {
        "median_ms": number(MIN_MS, MAX_MS),
        "p25_ms": number(MIN_MS, MAX_MS),
        "p75_ms": number(MIN_MS, MAX_MS),
        "n": integer(1, 1_000_000),
    },
    optional=("n",),
)
RECORD = obj(
    {
        "version": integer(VERSION, VERSION),
        "key": json_value(10_000),
        "measured": mapping(TIMES, max_len=len(MEASURED), min_len=2, key_schema=text(32, MEASURED)),
        "choice": text(32, MEASURED),
        "measured_at": text(64),
        "load": array(number(0.0, 1e6), max_len=3),
    },
    optional=("measured_at", "load"),
)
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


def cache_root() -> Optional[Path]:
    """``$EDGEQ_CACHE``, else ``$XDG_CACHE_HOME/edgeq``, else ``~/.cache/edgeq``; None when there
    is no home folder to find (HOME unset and no passwd entry): then nothing is cached."""
    try:
        if os.environ.get(CACHE_ENV):
            return Path(os.environ[CACHE_ENV]).expanduser()
        xdg = os.environ.get("XDG_CACHE_HOME")
        return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "edgeq"
    except (RuntimeError, KeyError, OSError):  # Path.home() / expanduser() without a home
        return None


def _where() -> str:
    root = cache_root()
    return str(root / "autotune") if root is not None else "no cache (no home folder; set EDGEQ_CACHE)"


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
    model_path: Path, names: Sequence[str], threads: Optional[int], options: Dict[str, Any]
) -> Dict[str, Any]:
    """What a measurement depends on (see the module docstring)."""
    from ...fileio import file_sha256
    from ...version import __version__

    cpu, cls, _ = cpu_facts()
    return {
        "cpu": cpu,
        "int8_class": cls,
        "cores": _cores(),
        "model_sha256": file_sha256(model_path),
        "libraries": library_versions(names),
        "edgeq": __version__,
        "threads": threads,
        "candidates": list(names),
        "options": {str(k): str(v) for k, v in sorted(options.items())},
    }


def _cores() -> int:
    from ..timing import available_cores

    return available_cores()


def record_path(key: Dict[str, Any]) -> Optional[Path]:
    """The cache entry of ``key``; None when there is no cache (:func:`cache_root`)."""
    root = cache_root()
    if root is None:
        return None
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    return root / "autotune" / f"{digest}.json"


def check_record(path: Path, key: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """The record at ``path`` when it is a complete record of ``key``; None when there is none.
    An entry that is there but unusable (not a regular file, too large, not JSON, outside
    :data:`RECORD`, another key, a choice that is not its fastest) raises one EdgeqError line."""
    if not os.path.lexists(str(path)):
        return None
    rec = read_record(path, RECORD, f"autotune cache entry '{path.name}'", MAX_BYTES)
    if rec["key"] != key:
        raise EdgeqError(f"autotune cache entry '{path.name}' is the record of another key")
    m = rec["measured"]
    bad = [n for n in m if n not in key["candidates"]]
    if bad:
        raise EdgeqError(
            f"autotune cache entry '{path.name}': 'measured.{bad[0]}' is not a candidate of this file"
        )
    for n, t in m.items():
        if not t["p25_ms"] <= t["median_ms"] <= t["p75_ms"]:
            raise EdgeqError(
                f"autotune cache entry '{path.name}': 'measured.{n}' has p25 <= median <= p75 false"
            )
    if rec["choice"] not in m or m[rec["choice"]]["median_ms"] != min(t["median_ms"] for t in m.values()):
        raise EdgeqError(
            f"autotune cache entry '{path.name}': 'choice' {rec['choice']!r} is not its fastest row"
        )
    return rec


def load_record(path: Optional[Path], key: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """The record at ``path`` when it is a complete record of ``key``; None otherwise (measure again)."""
    if path is None:
        return None
    try:
        return check_record(path, key)
    except EdgeqError:
        return None


@contextlib.contextmanager
def measuring_lock(path: Optional[Path]) -> Iterator[bool]:
    """Hold an exclusive flock on ``<entry>.lock`` beside the cache entry (at most
    :data:`LOCK_WAIT_S` waited for); yields whether it is held (False: no cache, no fcntl, a
    folder that cannot be written, or the wait ran out: measure without it)."""
    if path is None or fcntl is None:
        yield False
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(
            str(path.with_name(path.name + ".lock")),
            os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0),
            0o644,
        )
    except OSError:
        yield False
        return
    held = False
    try:
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                held = True
                break
            except OSError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        yield held
    finally:
        os.close(fd)  # closing drops the lock


def save_record(path: Optional[Path], rec: Dict[str, Any]) -> Optional[str]:
    """Write ``rec`` atomically; the reason in one line when it could not be (never raises)."""
    from ...fileio import atomic_write_text

    if path is None:
        return "no cache folder (no home folder; set EDGEQ_CACHE)"
    try:
        atomic_write_text(path, json.dumps(rec, indent=1, sort_keys=True) + "\n")
    except (EdgeqError, OSError) as e:
        return first_line(e)
    return None


def measure(
    model_path: Path, infos: Sequence[Any], threads: Optional[int], options: Dict[str, Any], create: Create
) -> Tuple[Dict[str, Dict[str, float]], List[str]]:
    """Interleaved network calls of every row that starts: ({name: {median_ms, p25_ms, p75_ms, n}},
    [why not])."""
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
        for _, b in built:
            for _ in range(WARMUP):
                b.infer(batch)
        times: Dict[str, List[float]] = {n: [] for n, _ in built}
        t_start = time.perf_counter()
        for rnd in range(ROUNDS):
            order = built[rnd % len(built) :] + built[: rnd % len(built)]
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
    return " < ".join(
        f"{n} {m[n]['median_ms']:.1f} ms (IQR {m[n]['p25_ms']:.1f}-{m[n]['p75_ms']:.1f})"
        for n in sorted(m, key=lambda n: m[n]["median_ms"])
    )


def _when(rec: Dict[str, Any]) -> str:
    load = rec.get("load") or []
    return (
        f"{rec.get('measured_at', '?')}, load {'/'.join(f'{v:.2f}' for v in load)}"
        if load
        else str(rec.get("measured_at", "?"))
    )


def why_not_cached(
    measured: Dict[str, Dict[str, float]], load: Tuple[float, ...], cores: int
) -> Optional[str]:
    """Why a measurement must not be kept (module docstring), or None when it may."""
    if load and load[0] > BUSY_LOAD * max(cores, 1):
        return f"load {load[0]:.2f} on {cores} cores while measuring; measured again at the next start"
    ranked = sorted(measured, key=lambda n: measured[n]["median_ms"])
    if len(ranked) > 1 and measured[ranked[0]]["p75_ms"] >= measured[ranked[1]]["p25_ms"]:
        return (
            f"{ranked[0]} and {ranked[1]} overlap (IQRs); too close to call, measured again at the next start"
        )
    return None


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
    path = record_path(key)
    ignored = ""
    rec = None
    with measuring_lock(path) as held:
        if (
            how == "on" and path is not None
        ):  # read under the lock: a start that waited finds the other's entry
            try:
                rec = check_record(path, key)
            except EdgeqError as e:
                ignored = f"; ignored the cached entry: {first_line(e, limit=160)}"
        if rec is not None:
            note = f"measured fastest on this machine ({_when(rec)}): {summary(rec)}"
        else:
            load = _load()
            measured, failed = measure(Path(model_path), cpu_rows, threads, options, create)
            if len(measured) < 2:
                return infos, (
                    "not measured: "
                    + ("; ".join(failed) or "fewer than two CPU backends start")
                    + "; rule order"
                    + ignored
                )
            rec = {
                "version": VERSION,
                "key": key,
                "measured": measured,
                "choice": min(measured, key=lambda n: measured[n]["median_ms"]),
                "measured_at": time.strftime("%Y-%m-%d %H:%M:%S"),
                "load": list(load),
            }
            why = why_not_cached(measured, load, _cores())
            if why is None and not held and path is not None and fcntl is not None:
                why = "another start held the cache lock; measured again at the next start"
            if why is None:
                why = save_record(path, rec)
            skipped = f"; skipped {'; '.join(failed)}" if failed else ""
            note = (
                f"measured now: {summary(rec)}" + (f" (not cached: {why})" if why else "") + skipped + ignored
            )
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
    rec = load_record(record_path(key), key)
    if rec is None:
        return (
            f"not measured yet here: the first auto start times {', '.join(i.name for i in cpu_rows)} "
            f"(a few seconds, once) and caches it in {_where()}"
        )
    return f"cached measurement ({_when(rec)}): {summary(rec)} -> {rec['choice']}"


def explain_lines(model_path: Optional[Path] = None, infos: Sequence[Any] = ()) -> List[str]:
    """The CPU's int8 class and auto's measured choice, for ``edgeq backends --explain``."""
    from ..cpu import isa_line

    lines = [
        isa_line(),
        f"auto on CPUs: measures its CPU backends once per machine and model, cached in {_where()} "
        f"({MODE_ENV}={mode()}; off: rule order)",
    ]
    if model_path is not None:
        lines.append(f"auto for '{Path(model_path).name}': {cached_note(Path(model_path), infos)}")
    return lines


__all__ = [
    "CACHE_ENV",
    "MODE_ENV",
    "RECORD",
    "cache_key",
    "cache_root",
    "cached_note",
    "check_record",
    "explain_lines",
    "load_record",
    "measure",
    "measuring_lock",
    "mode",
    "record_path",
    "save_record",
    "tuned_order",
    "why_not_cached",
]
