"""Autotune through the one measurement helper: values read back are checked, special files
refused, one lock (its wait bounded and said, a lock that cannot be taken named), quiet
measurements only, a cache that may be absent, a backend that fails to import is skipped."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any, Dict

import pytest

from edgeq import fileio
from edgeq.runtime.backends import autotune, measured

from .test_autotune import ROWS, Factory, use_step_clock


@pytest.fixture
def model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("EDGEQ_AUTOTUNE", raising=False)
    monkeypatch.setattr(measured, "load_now", lambda: (0.0, 0.0, 0.0))
    use_step_clock(monkeypatch)
    path = tmp_path / "m.int8.onnx"
    path.write_bytes(b"model bytes")
    return path


def _entry(model: Path) -> Path:
    autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 1.0, "ort-int8": 4.0}))
    (f,) = (model.parent / "cache" / "autotune").glob("*.json")
    return f


def _edit(rec: Dict[str, Any], change: str) -> Any:
    if change == "deep":
        return "[" * 30_000 + "]" * 30_000  # 60 KB, under the size cap
    rec = json.loads(json.dumps(rec))
    m = rec["measured"]
    edits = {
        "choice-list": lambda: rec.update(choice=[]),
        "choice-unknown": lambda: rec.update(choice="trt-int8"),
        "load-text": lambda: rec.update(load="abc"),
        "load-list-text": lambda: rec.update(load=["abc"]),
        "huge-int": lambda: m["openvino"].update(median_ms=10**400),
        "tiny-float": lambda: m["ort-int8"].update(median_ms=1e-300, p25_ms=1e-300, p75_ms=1e-300),
        "bool": lambda: m["openvino"].update(median_ms=True),
        "nan": lambda: m["openvino"].update(median_ms=float("nan")),
        "negative": lambda: m["openvino"].update(p25_ms=-1.0),
        "measured-list": lambda: rec.update(measured=[1, 2]),
        "wrong-choice": lambda: rec.update(choice="ort-int8"),  # not its fastest row
        "n-float": lambda: m["openvino"].update(n=2.5),
        "version-bool": lambda: rec.update(version=True),
    }
    edits[change]()
    return json.dumps(rec)  # NaN written as JSON's NaN, 10**400 as its 401 digits


CHANGES = [
    "deep",
    "choice-list",
    "choice-unknown",
    "load-text",
    "load-list-text",
    "huge-int",
    "tiny-float",
    "bool",
    "nan",
    "negative",
    "measured-list",
    "wrong-choice",
    "n-float",
    "version-bool",
]


@pytest.mark.parametrize("change", CHANGES)
def test_a_bad_value_read_back_is_ignored_with_a_note_and_measured_again(model: Path, change: str) -> None:
    f = _entry(model)
    f.write_text(_edit(json.loads(f.read_text()), change))
    make = Factory({"openvino": 1.0, "ort-int8": 4.0})
    order, note = autotune.tuned_order(model, ROWS, None, {}, make)
    assert make.calls, "measured again"
    assert note.startswith("measured now") and "ignored the cached entry" in note and "\n" not in note
    assert [r.name for r in order][1] == "openvino"  # the 1e-300 entry did not win
    assert json.loads(f.read_text())["choice"] == "openvino"  # replaced by a good record
    assert "cached measurement" in autotune.cached_note(model, ROWS)


def test_a_fifo_as_the_cache_entry_is_refused_at_once(model: Path) -> None:
    f = _entry(model)
    f.unlink()
    os.mkfifo(f)
    make = Factory({"openvino": 1.0, "ort-int8": 4.0})
    result: Dict[str, Any] = {}
    t = threading.Thread(
        target=lambda: result.update(r=autotune.tuned_order(model, ROWS, None, {}, make)), daemon=True
    )
    t.start()
    t.join(60)  # a hang would block here for ever; the reader opens with O_NONBLOCK and returns at once
    assert not t.is_alive()
    _, note = result["r"]
    assert "FIFO" in note and "ignored the cached entry" in note
    assert f.is_file() and json.loads(f.read_text())["choice"] == "openvino"  # replaced by a good record


def test_no_home_folder_means_no_cache_not_an_error(model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("EDGEQ_CACHE", "XDG_CACHE_HOME", "HOME"):
        monkeypatch.delenv(name, raising=False)
    import pathlib

    def no_home() -> Path:
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(pathlib.Path, "home", staticmethod(no_home))
    assert measured.cache_root() is None
    order, note = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 4.0, "ort-int8": 1.0}))
    assert order[1].name == "ort-int8" and "not cached: no cache folder" in note
    assert "no cache" in " ".join(autotune.explain_lines())


@pytest.mark.parametrize(
    "load, spread, why",
    [
        ((7.65, 5.0, 3.0), None, "load 7.65"),
        ((0.0, 0.0, 0.0), "overlap", "overlap"),
    ],
)
def test_a_loaded_or_undecided_measurement_is_used_not_cached(
    model: Path, monkeypatch: pytest.MonkeyPatch, load: Any, spread: Any, why: str
) -> None:
    monkeypatch.setattr(measured, "load_now", lambda: load)
    monkeypatch.setattr(measured, "cores", lambda: 2)
    if spread:

        def overlapping(*a: Any) -> Any:
            return (
                {
                    "openvino": measured.Timings(10.0, 9.0, 12.0, 7),
                    "ort-int8": measured.Timings(11.0, 10.5, 13.0, 7),
                },
                [],
            )

        monkeypatch.setattr(autotune, "measure", overlapping)
    order, note = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 1.0, "ort-int8": 6.0}))
    assert order[1].name == "openvino" and "not cached: " in note and why in note
    assert not list((model.parent / "cache").rglob("*.json"))  # measured again next time


def test_pure_rule_for_caching() -> None:
    T = measured.Timings
    quiet = {"a": T(1.0, 0.9, 1.1), "b": T(3.0, 2.9, 3.1)}
    assert measured.why_not_cached(quiet, (0.5,), 2) is None
    assert measured.why_not_cached(quiet, (1.01,), 2) is not None  # 0.5 per core on 2 cores
    assert measured.why_not_cached(quiet, (), 2) is None  # no load average on this system
    close = {**quiet, "b": T(1.2, 1.1, 1.3)}  # p75 of a == p25 of b
    assert measured.why_not_cached(close, (0.0,), 2) is not None


def _hold_lock_elsewhere(lock: Path) -> Any:
    """Another process holding the cache lock until its stdin closes."""
    import subprocess
    import sys

    code = (
        "import fcntl, os, sys\n"
        f"fd = os.open({str(lock)!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "print('held', flush=True)\n"
        "sys.stdin.read()\n"
    )
    lock.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_start_waits_for_the_lock_and_reads_what_the_other_cached(model: Path) -> None:
    from edgeq.fileio import exclusive_lock

    key = autotune.cache_key(model, ["openvino", "ort-int8"], None, {})
    path = measured.record_path(key)
    first = Factory({"openvino": 1.0, "ort-int8": 4.0})
    with exclusive_lock(measured.cache_folder() / measured.LOCK_NAME, 1.0) as lock:  # another start measuring
        assert lock.held
        done: Dict[str, Any] = {}
        t = threading.Thread(
            target=lambda: done.update(r=autotune.tuned_order(model, ROWS, None, {}, second)), daemon=True
        )
        second = Factory({"openvino": 4.0, "ort-int8": 1.0})
        t.start()
        t.join(0.3)
        assert t.is_alive() and second.calls == []  # waiting, not measuring beside it
        t1, t4 = measured.Timings(1.0, 0.9, 1.1, 7), measured.Timings(4.0, 3.9, 4.1, 7)
        rec = measured.Record(
            key, {"openvino": t1, "ort-int8": t4}, "openvino", measured_at="2026-01-01 00:00:00"
        )
        assert measured.save_record(path, rec) is None
    t.join(60)
    assert not t.is_alive() and second.calls == [] and first.calls == []
    assert done["r"][1].startswith("measured fastest on this machine")


def test_a_lock_held_elsewhere_bounds_the_wait_and_the_note_says_so(
    model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another process keeps the cache lock: each start waits at most LOCK_WAIT_S once per
    process, measures, uses the result, caches nothing, and its note says it waited and why."""
    import time

    monkeypatch.setattr(measured, "LOCK_WAIT_S", 0.6)
    monkeypatch.setattr(fileio, "_given_up", set())
    proc = _hold_lock_elsewhere(model.parent / "cache" / "autotune" / measured.LOCK_NAME)
    try:
        t0 = time.monotonic()
        order, note = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 4.0, "ort-int8": 1.0}))
        first = time.monotonic() - t0
        t0 = time.monotonic()
        _, note2 = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 4.0, "ort-int8": 1.0}))
        second = time.monotonic() - t0
    finally:
        proc.communicate("")
    assert order[1].name == "ort-int8" and note.startswith("measured now")
    assert "not cached: another process holds the lock" in note and "waited 0.6 s for the cache lock" in note
    assert 0.55 <= first and second < 0.5  # the second start of this process does not wait again
    assert "another process holds the lock" in note2 and "waited" not in note2
    assert not list((model.parent / "cache").rglob("*.json"))


@pytest.mark.parametrize("where", ["file", "devnull", "lock-folder"])
def test_a_cache_that_cannot_be_locked_says_why(
    model: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    """EDGEQ_CACHE naming a file or /dev/null, or a lock path that is a folder: one honest line
    (what the path is), never 'another start held the cache lock'."""
    if where == "file":
        blocker = model.parent / "cache-file"
        blocker.write_text("a file where the cache folder should be")
        monkeypatch.setenv("EDGEQ_CACHE", str(blocker))
        want = "is a regular file, not a folder"
    elif where == "devnull":
        monkeypatch.setenv("EDGEQ_CACHE", os.devnull)
        want = "'/dev/null' is a character device, not a folder"
    else:
        (model.parent / "cache" / "autotune" / measured.LOCK_NAME).mkdir(parents=True)
        want = "it is a folder, not a lock file"
    order, note = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 4.0, "ort-int8": 1.0}))
    assert order[1].name == "ort-int8" and "not cached: cannot lock " in note and want in note
    assert "another" not in note and "\n" not in note
    if where != "lock-folder":
        assert f"EDGEQ_CACHE={os.environ['EDGEQ_CACHE']}" in note


def test_a_backend_whose_library_raises_on_import_is_skipped_with_its_reason(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The real base class: a library that raises RuntimeError on import is one EdgeqError line."""
    from edgeq.errors import EdgeqError
    from edgeq.runtime.backends.base import Backend

    real_import = __import__

    def fake_import(name: str, *a: Any, **kw: Any) -> Any:
        if name == "openvino":
            raise RuntimeError("Cannot load library 'libopenvino.so.2420'\nframe 1")
        return real_import(name, *a, **kw)

    monkeypatch.setattr("builtins.__import__", fake_import)
    b = Backend.__new__(Backend)
    b.name = "openvino"
    with pytest.raises(EdgeqError, match="fails to import: RuntimeError: Cannot load library") as e:
        b._require("openvino")
    assert "\n" not in str(e.value)


def test_measure_skips_a_row_that_raises_anything(model: Path) -> None:
    class Make(Factory):
        def __call__(self, info, path, threads, options):  # type: ignore[no-untyped-def]
            if info.name == "openvino":
                raise RuntimeError("OpenVINO exploded on import")
            return super().__call__(info, path, threads, options)

    order, note = autotune.tuned_order(model, ROWS, None, {}, Make({"ort-int8": 1.0}))
    assert order == ROWS and "openvino (failed to start: RuntimeError: OpenVINO exploded on import)" in note


def test_runtime_auto_with_a_fifo_as_its_cache_entry_starts(
    int8_path,
    tmp_path: Path,  # type: ignore[no-untyped-def]
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The real rows: Runtime(backend="auto") finds a FIFO where its entry should be, says so, measures."""
    pytest.importorskip("openvino")
    from edgeq import Runtime
    from edgeq.runtime.backends import candidates

    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("EDGEQ_AUTOTUNE", raising=False)
    rows = [i.name for i in candidates(int8_path) if i.name in autotune.MEASURED and i.available()]
    path = measured.record_path(autotune.cache_key(Path(int8_path), rows, None, {}))
    path.parent.mkdir(parents=True)
    os.mkfifo(path)
    out: Dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.update(rt=Runtime(int8_path, backend="auto")), daemon=True)
    t.start()
    t.join(300)
    assert not t.is_alive() and "rt" in out
    text = out["rt"].describe()
    assert "is a FIFO (named pipe)" in text and "ignored the cached entry" in text and "measured now" in text
