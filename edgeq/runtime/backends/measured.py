"""The one measurement helper: interleaved timing and the choice cached per machine.

Two choices are measured on the machine that runs them, never ruled: which CPU backend runs a
file fastest (:mod:`.autotune`) and which exact path an INT8 file takes, refined INT8 or its fp32
twin alone (:func:`edgeq.runtime.refine.refiner.choose_path`). Both go through here:

- **Timing**: :func:`interleaved` runs every candidate in rounds, the order rotated each round,
  untimed warm-up calls first, a round budget after a minimum of rounds; each candidate's times
  are one :class:`Timings` (median and quartiles, in ms).
- **The record**: :class:`Record` (the key the measurement depends on, the :class:`Timings` per
  candidate, the fastest as its choice, when and under what load), written as JSON and decoded
  by one function (:func:`decode_record`) with the one record reader
  (:func:`edgeq.runtime.records.read_record`: a regular file only, never a FIFO waited on, at
  most :data:`MAX_BYTES`, nesting bounded, :data:`RECORD`'s types and ranges), then checked
  against its key (candidates, quartile order, the choice its fastest); the record is declared
  once as a frozen dataclass (:func:`edgeq.runtime.records.declared`). An entry that does not
  pass is ignored, said in the note, and measured again.
- **The cache**: one root (``$EDGEQ_CACHE``, else ``$XDG_CACHE_HOME/edgeq``, else
  ``~/.cache/edgeq``; none without a home folder: then nothing is cached), one folder
  ``<root>/autotune`` with one JSON file per key, written atomically (:mod:`edgeq.fileio`).
- **One lock**: measure-and-write runs under the one lock file of that folder
  (:func:`edgeq.fileio.exclusive_lock`), waited for at most :data:`LOCK_WAIT_S` once per process;
  a start that waited reads what the other one cached instead of measuring at half speed beside
  it. A lock that cannot be taken (another process keeps it, ``EDGEQ_CACHE`` names a file,
  ``/dev/null``, a lock path that is a folder) means: measured, used, not cached, and the note
  says why (that reason first, also on a busy machine) and how long it waited.
- **Only quiet, decisive measurements are kept**: not when the 1-minute load average before
  measuring was above :data:`BUSY_LOAD` per usable core, nor when the winner's spread overlaps
  the runner-up's (its p75 at or above the other's p25). The choice is still used for this run.
- ``EDGEQ_AUTOTUNE``: ``on`` (default), ``off`` (rule order, nothing measured or read),
  ``remeasure`` (measure again and replace the record).

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, choice_error, first_line
from ..records import array, declared, encode, integer, json_value, mapping, number, read_record, record, text

CACHE_ENV = "EDGEQ_CACHE"
MODE_ENV = "EDGEQ_AUTOTUNE"
MODES = ("on", "off", "remeasure")
VERSION = 2
MAX_BYTES = 64 * 1024
MAX_CANDIDATES = 8
LOCK_NAME = ".lock"
LOCK_WAIT_S = 20.0  # the longest wait for another start's measurement (builds + a round budget)
BUSY_LOAD = 0.5  # 1-minute load average per usable core above which a measurement is not cached
MIN_MS, MAX_MS = 1e-3, 1e6  # one timed call: above 1 us, below 1000 s


@dataclass(frozen=True)
class Timings:
    """One candidate's timed calls: median and quartiles (ms) over ``n`` calls."""

    median_ms: float = declared(number(MIN_MS, MAX_MS))
    p25_ms: float = declared(number(MIN_MS, MAX_MS))
    p75_ms: float = declared(number(MIN_MS, MAX_MS))
    n: int = declared(integer(1, 1_000_000), default=1)

    @classmethod
    def of(cls, ms: Sequence[float]) -> Timings:
        p25, med, p75 = np.percentile(np.asarray(ms, dtype=np.float64), [25, 50, 75])
        return cls(float(med), float(p25), float(p75), len(ms))

    def text(self) -> str:
        return f"{self.median_ms:.1f} ms (IQR {self.p25_ms:.1f}-{self.p75_ms:.1f})"


@dataclass(frozen=True)
class Record:
    """One cached measurement: its key, each candidate's :class:`Timings`, the fastest (``choice``),
    when and under what load it ran, and named side figures (``extra``: the INT8 pass alone).
    Declared once (:mod:`edgeq.runtime.records`): :meth:`to_dict` writes it, :func:`decode_record`
    reads it back."""

    key: Dict[str, Any] = declared(json_value(10_000))
    measured: Dict[str, Timings] = declared(
        mapping(record(Timings), max_len=MAX_CANDIDATES, min_len=2, key_schema=text(32, nonempty=True))
    )
    choice: str = declared(text(32))
    version: int = declared(integer(VERSION, VERSION), default=VERSION)
    measured_at: str = declared(text(64), default="")
    load: Tuple[float, ...] = declared(array(number(0.0, 1e6), max_len=3), default=())
    extra: Optional[Dict[str, float]] = declared(
        mapping(number(MIN_MS, MAX_MS), max_len=4, key_schema=text(32, nonempty=True)), default=None
    )

    def to_dict(self) -> Dict[str, Any]:
        measured = {n: encode(t) for n, t in self.measured.items()}
        return dict(encode(self), measured=measured, load=list(self.load))

    def figure(self, name: str, default: float) -> float:
        return float((self.extra or {}).get(name, default))

    def when(self) -> str:
        at = self.measured_at or "?"
        return f"{at}, load {'/'.join(f'{v:.2f}' for v in self.load)}" if self.load else at

    def summary(self) -> str:
        """``openvino 74.9 ms (IQR 74.1-76.0) < ort-int8 82.9 ms (...)``, fastest first."""
        m = self.measured
        return " < ".join(f"{n} {m[n].text()}" for n in sorted(m, key=lambda n: m[n].median_ms))


#: What a cache entry must hold (read back by :func:`edgeq.runtime.records.read_record`).
RECORD = record(Record)


def fastest(measured: Dict[str, Timings]) -> str:
    """The candidate with the lowest median (the first of a tie, in the order measured)."""
    return min(measured, key=lambda n: measured[n].median_ms)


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


def cache_folder() -> Optional[Path]:
    root = cache_root()
    return root / "autotune" if root is not None else None


def where() -> str:
    folder = cache_folder()
    return str(folder) if folder is not None else f"no cache (no home folder; set {CACHE_ENV})"


def record_path(key: Dict[str, Any]) -> Optional[Path]:
    """The cache entry of ``key``; None when there is no cache (:func:`cache_root`)."""
    folder = cache_folder()
    if folder is None:
        return None
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    return folder / f"{digest}.json"


def decode_record(path: Path, key: Dict[str, Any]) -> Optional[Record]:
    """The record at ``path`` when it is a complete record of ``key``; None when there is none.
    An entry that is there but unusable (not a regular file, too large, not JSON, outside
    :data:`RECORD`, another key, a candidate the key lacks, quartiles out of order, a choice that
    is not its fastest) raises one EdgeqError line."""
    if not os.path.lexists(str(path)):
        return None
    where_ = f"cache entry '{path.name}'"
    rec: Record = read_record(path, RECORD, where_, MAX_BYTES)
    if rec.key != key:
        raise EdgeqError(f"{where_} is the record of another key")
    measured = rec.measured
    bad = [n for n in measured if n not in key.get("candidates", ())]
    if bad:
        raise EdgeqError(f"{where_}: 'measured.{bad[0]}' is not a candidate of this file")
    for n, t in measured.items():
        if not t.p25_ms <= t.median_ms <= t.p75_ms:
            raise EdgeqError(f"{where_}: 'measured.{n}' has p25 <= median <= p75 false")
    order = [n for n in key["candidates"] if n in measured]
    if rec.choice != fastest({n: measured[n] for n in order}):
        raise EdgeqError(f"{where_}: 'choice' {rec.choice!r} is not its fastest")
    return rec


def save_record(path: Optional[Path], rec: Record) -> Optional[str]:
    """Write ``rec`` atomically; the reason in one line when it could not be (never raises)."""
    from ...fileio import atomic_write_text

    if path is None:
        return f"no cache folder (no home folder; set {CACHE_ENV})"
    try:
        atomic_write_text(path, json.dumps(rec.to_dict(), indent=1, sort_keys=True) + "\n")
    except (EdgeqError, OSError) as e:
        return first_line(e)
    return None


def interleaved(
    candidates: Sequence[Tuple[str, Callable[[], Any]]],
    warmup: int,
    rounds: int,
    min_rounds: int,
    budget_s: float,
) -> Dict[str, Timings]:
    """Each candidate's :class:`Timings`: ``warmup`` untimed calls each, then rounds of one timed
    call each, the order rotated every round, until ``rounds`` rounds or, after ``min_rounds``,
    ``budget_s`` seconds."""
    for _, fn in candidates:
        for _ in range(warmup):
            fn()
    times: Dict[str, List[float]] = {n: [] for n, _ in candidates}
    start = time.perf_counter()
    for rnd in range(rounds):
        k = rnd % len(candidates)
        for name, fn in list(candidates[k:]) + list(candidates[:k]):
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
        if rnd + 1 >= min_rounds and time.perf_counter() - start > budget_s:
            break
    return {n: Timings.of(ms) for n, ms in times.items()}


def load_now() -> Tuple[float, ...]:
    try:
        return tuple(round(v, 2) for v in os.getloadavg())
    except (OSError, AttributeError):  # pragma: no cover (no load average on this system)
        return ()


def cores() -> int:
    from ..timing import available_cores

    return available_cores()


def why_not_cached(measured: Dict[str, Timings], load: Tuple[float, ...], n_cores: int) -> Optional[str]:
    """Why a measurement must not be kept (module docstring), or None when it may."""
    if load and load[0] > BUSY_LOAD * max(n_cores, 1):
        return f"load {load[0]:.2f} on {n_cores} cores while measuring; measured again at the next start"
    ranked = sorted(measured, key=lambda n: measured[n].median_ms)
    if len(ranked) > 1 and measured[ranked[0]].p75_ms >= measured[ranked[1]].p25_ms:
        return (
            f"{ranked[0]} and {ranked[1]} overlap (IQRs); too close to call, measured again at the next start"
        )
    return None


#: What a measurement returns: each candidate's timings, side figures, the candidates that failed.
Measurement = Tuple[Dict[str, Timings], Dict[str, float], List[str]]


@dataclass(frozen=True)
class Outcome:
    """What :func:`measured_choice` found: the record (None: fewer than two candidates ran), whether
    it came from the cache, and what the note must say (an entry ignored, why the measurement is
    not cached, how long the lock was waited for, the candidates that failed)."""

    record: Optional[Record]
    cached: bool = False
    ignored: str = ""
    not_cached: str = ""
    waited_s: float = 0.0
    failed: Tuple[str, ...] = ()

    def remarks(self) -> str:
        """The note's tail: ``; waited 20.0 s for the cache lock; ignored the cached entry: ...``."""
        parts = [f"waited {self.waited_s:.1f} s for the cache lock"] if self.waited_s >= 0.5 else []
        if self.ignored:
            parts.append(f"ignored the cached entry: {self.ignored}")
        return "".join(f"; {p}" for p in parts)


def measured_choice(key: Dict[str, Any], measure: Callable[[], Measurement]) -> Outcome:
    """The cached record of ``key`` (``EDGEQ_AUTOTUNE=on``), else a fresh measurement, kept when it
    may be (quiet, decisive, the lock held); under the one lock, so a start that waited reads the
    other's record. ``measure`` runs only when needed."""
    from ...fileio import exclusive_lock

    path = record_path(key)
    folder = cache_folder()
    how = mode()
    ignored = ""
    if folder is None or path is None:
        lock_cm: Any = _no_lock(f"no cache folder (no home folder; set {CACHE_ENV})")
    else:
        lock_cm = exclusive_lock(folder / LOCK_NAME, LOCK_WAIT_S)
    with lock_cm as lock:
        if how == "on" and path is not None:
            try:
                rec = decode_record(path, key)
            except EdgeqError as e:
                rec, ignored = None, first_line(e, limit=160)
            if rec is not None:
                return Outcome(rec, cached=True, waited_s=lock.waited_s)
        load = load_now()
        measured, extra, failed = measure()
        if len(measured) < 2:
            return Outcome(None, ignored=ignored, waited_s=lock.waited_s, failed=tuple(failed))
        order = [n for n in key["candidates"] if n in measured]
        kept = {n: measured[n] for n in order}
        rec = Record(
            key,
            kept,
            fastest(kept),
            measured_at=time.strftime("%Y-%m-%d %H:%M:%S"),
            load=load,
            extra=dict(extra) or None,
        )
        busy = why_not_cached(rec.measured, load, cores())
        if not lock.held:  # first: no start can cache while it holds, whatever the load
            why: Optional[str] = _lock_text(lock.why, busy)
        else:
            why = busy if busy is not None else save_record(path, rec)
        return Outcome(rec, False, ignored, why or "", lock.waited_s, tuple(failed))


def _lock_text(why: str, busy: Optional[str] = None) -> str:
    """Why nothing was cached when the lock was not held; ``busy``: the other reason, when the
    measurement would not have been kept anyway (the load, too close to call)."""
    root = cache_root()
    env = f" ({CACHE_ENV}={os.environ[CACHE_ENV]})" if os.environ.get(CACHE_ENV) and root is not None else ""
    return f"{why}{env}; {busy if busy is not None else 'measured again at the next start'}"


class _no_lock:
    """The lock state when there is no cache folder at all."""

    def __init__(self, why: str) -> None:
        from ...fileio import LockState

        self.state = LockState(False, 0.0, why)

    def __enter__(self) -> Any:
        return self.state

    def __exit__(self, *exc: Any) -> None:
        return None


__all__ = [
    "CACHE_ENV",
    "MODE_ENV",
    "Outcome",
    "RECORD",
    "Record",
    "Timings",
    "cache_folder",
    "cache_root",
    "decode_record",
    "interleaved",
    "measured_choice",
    "mode",
    "record_path",
    "save_record",
    "why_not_cached",
]
