"""auto's measured choice: fastest CPU row first, measured once per machine and model, cached, explained."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.backends import autotune, measured
from edgeq.runtime.spec import ModelSpec

SPEC = ModelSpec(arch="tiny", input_size=24, output_size=6, heightmap_size=(64, 64))


@dataclass(frozen=True)
class Row:
    name: str
    installed: bool = True

    def available(self) -> bool:
        return self.installed

    def why_not(self) -> Any:
        return None if self.installed else "not installed"


class StepClock:
    """The measurement helper's ``time`` module in these tests: the real one, except
    ``perf_counter``, which only the fake backends move (each step by its own ms). The measured
    times are then exactly the backends' own, at any machine speed and load (a 1 ms and a 3 ms
    sleep can overlap on a busy machine, and overlapping spreads are, rightly, not cached)."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


CLOCK = StepClock()


def use_step_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(measured, "time", CLOCK)


class Slow:
    input_name, output_name = "heightmaps", "q"

    def __init__(self, ms: float) -> None:
        self.ms, self.closed = ms, False

    def infer(self, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        (batch,) = feeds.values()
        assert list(feeds) == ["heightmaps"] and batch.shape == (16, 4, 24, 24) and batch.dtype == np.float32
        CLOCK.now += self.ms / 1e3
        return {"q": batch}

    def close(self) -> None:
        self.closed = True


class Factory:
    """create(info, path, threads, options) as backends._create_row; times per row name, or an error."""

    def __init__(self, ms: Dict[str, Any]) -> None:
        self.ms = ms
        self.calls: List[str] = []
        self.built: List[Slow] = []

    def __call__(self, info: Row, path: Path, threads: Any, options: Dict[str, Any]):  # type: ignore[no-untyped-def]
        self.calls.append(info.name)
        if isinstance(self.ms[info.name], str):
            raise EdgeqError(self.ms[info.name])
        b = Slow(self.ms[info.name])
        self.built.append(b)
        return b, SPEC, {}


ROWS = [Row("trt-int8"), Row("openvino"), Row("ort-int8")]


@pytest.fixture
def model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("EDGEQ_AUTOTUNE", raising=False)
    monkeypatch.setattr(
        measured, "load_now", lambda: (0.0, 0.0, 0.0)
    )  # a quiet machine: measurements are kept
    use_step_clock(monkeypatch)
    path = tmp_path / "m.int8.onnx"
    path.write_bytes(b"model bytes")
    return path


def test_fastest_cpu_row_first_gpu_row_keeps_its_place_then_cached(model: Path) -> None:
    make = Factory({"openvino": 6.0, "ort-int8": 1.0})
    order, note = autotune.tuned_order(model, ROWS, None, {}, make)
    assert [r.name for r in order] == ["trt-int8", "ort-int8", "openvino"]
    assert note.startswith("measured now: ort-int8 ") and " < openvino " in note
    assert sorted(set(make.calls)) == ["openvino", "ort-int8"] and all(b.closed for b in make.built)
    files = list((model.parent / "cache" / "autotune").glob("*.json"))
    assert len(files) == 1
    rec = json.loads(files[0].read_text())
    assert rec["choice"] == "ort-int8" and rec["key"]["model_sha256"] and rec["key"]["int8_class"]
    assert rec["measured"]["openvino"]["median_ms"] > rec["measured"]["ort-int8"]["median_ms"]
    again = Factory({"openvino": 1.0, "ort-int8": 6.0})  # would measure the other way: must not be asked
    order2, note2 = autotune.tuned_order(model, ROWS, None, {}, again)
    assert again.calls == [] and [r.name for r in order2] == ["trt-int8", "ort-int8", "openvino"]
    assert note2.startswith("measured fastest on this machine (") and "-> " not in note2
    assert "cached measurement" in autotune.cached_note(
        model, ROWS
    ) and "-> ort-int8" in autotune.cached_note(model, ROWS)


def test_another_model_threads_or_options_is_another_measurement(model: Path) -> None:
    autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 1.0, "ort-int8": 3.0}))
    for threads, options in ((1, {}), (None, {"spin": "1"})):
        make = Factory({"openvino": 1.0, "ort-int8": 3.0})
        autotune.tuned_order(model, ROWS, threads, options, make)
        assert make.calls
    model.write_bytes(b"other weights")
    make = Factory({"openvino": 3.0, "ort-int8": 1.0})
    order, _ = autotune.tuned_order(model, ROWS, None, {}, make)
    assert make.calls and order[1].name == "ort-int8"


@pytest.mark.parametrize(
    "content", [b"{not json", b"[1, 2]", b'{"version": 1}', b" " * (measured.MAX_BYTES + 1)]
)
def test_a_bad_cache_file_is_measured_again(model: Path, content: bytes) -> None:
    autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 1.0, "ort-int8": 3.0}))
    (f,) = (model.parent / "cache" / "autotune").glob("*.json")
    f.write_bytes(content)
    make = Factory({"openvino": 1.0, "ort-int8": 3.0})
    _, note = autotune.tuned_order(model, ROWS, None, {}, make)
    assert make.calls and note.startswith("measured now")
    assert f"ignored the cached entry: cache entry '{f.name}'" in note  # said, not re-measured silently
    assert json.loads(f.read_text())["choice"] == "openvino"  # replaced by a good record


def test_a_record_of_another_key_is_not_used(model: Path) -> None:
    autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 1.0, "ort-int8": 3.0}))
    (f,) = (model.parent / "cache" / "autotune").glob("*.json")
    rec = json.loads(f.read_text())
    rec["key"]["int8_class"] = (
        "amx" if rec["key"]["int8_class"] != "amx" else "avx2"
    )  # copied from another CPU
    f.write_text(json.dumps(rec))
    make = Factory({"openvino": 1.0, "ort-int8": 3.0})
    autotune.tuned_order(model, ROWS, None, {}, make)
    assert make.calls


def test_modes_off_and_remeasure_and_a_bad_value(model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "off")
    make = Factory({"openvino": 6.0, "ort-int8": 1.0})
    order, note = autotune.tuned_order(model, ROWS, None, {}, make)
    assert order == ROWS and make.calls == [] and "EDGEQ_AUTOTUNE=off" in note
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "remeasure")
    for _ in range(2):
        make = Factory({"openvino": 6.0, "ort-int8": 1.0})
        autotune.tuned_order(model, ROWS, None, {}, make)
        assert make.calls
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "sometimes")
    with pytest.raises(EdgeqError, match="sometimes") as e:
        autotune.tuned_order(model, ROWS, None, {}, make)
    assert "\n" not in str(e.value) and "on" in str(e.value) and "remeasure" in str(e.value)


def test_nothing_to_measure_or_a_row_that_cannot_start(model: Path) -> None:
    one = [Row("trt-int8"), Row("openvino"), Row("ort-int8", installed=False)]
    make = Factory({"openvino": 1.0, "ort-int8": 1.0})
    assert autotune.tuned_order(model, one, None, {}, make) == (one, "") and make.calls == []
    make = Factory({"openvino": "openvino: cannot compile 'm.int8.onnx' for CPU: bad op", "ort-int8": 1.0})
    order, note = autotune.tuned_order(model, ROWS, None, {}, make)
    assert (
        order == ROWS
        and note.startswith("not measured: openvino (openvino: cannot compile")
        and "rule order" in note
    )
    assert not list((model.parent / "cache").rglob("*.json"))


def test_an_unwritable_cache_is_said_not_raised(model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = model.parent / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("EDGEQ_CACHE", str(blocker))
    order, note = autotune.tuned_order(model, ROWS, None, {}, Factory({"openvino": 4.0, "ort-int8": 1.0}))
    assert order[1].name == "ort-int8" and "(not cached: " in note


def test_runtime_auto_measures_once_and_explains(onnx_path, int8_path, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The real rows on the INT8 fixture: both CPU libraries measured, the note in describe(), cached."""
    pytest.importorskip("openvino")
    from edgeq.runtime import backends

    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("EDGEQ_AUTOTUNE", raising=False)
    monkeypatch.setattr(measured, "why_not_cached", lambda *a: None)  # kept even on a busy test machine
    be, _, _ = backends.open_backend("auto", int8_path)
    assert "measured now: " in be.describe() and "openvino" in be.describe() and "ort-int8" in be.describe()
    first = be.name
    be.close()
    be, _, _ = backends.open_backend("auto", int8_path)
    assert be.name == first and "measured fastest on this machine" in be.describe()
    be.close()
    lines = backends.explain(int8_path)
    assert any(line.startswith("int8 class: ") for line in lines)
    assert any("cached measurement" in line and f"-> {first}" in line for line in lines)
    assert backends.choose("auto", int8_path).info.name == first  # the CLI and bench ask the same rule
