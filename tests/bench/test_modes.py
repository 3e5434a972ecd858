"""Bench modes on the tiny fixture models: options per entry, --load, --compare, --soak, CLI errors.

Behaviour only (what is measured, how it is reported, which errors); no timing assertions.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edgeq.bench import format_compare, parse_entries_full, run_bench, write_json
from edgeq.bench.options import BenchOptions
from edgeq.bench.peers import headline, peer_backends
from edgeq.errors import EdgeqError

FIX = Path(__file__).resolve().parents[1] / "fixtures"
INT8 = FIX / "tiny-160.int8.onnx"
FP32 = FIX / "tiny-160.onnx"


def test_entries_with_options() -> None:
    got = parse_entries_full("ort-int8:spin=1, openvino:pin=0:streams=1@x.onnx,torch-bf16", "m")
    assert got == [
        ("ort-int8", "m", {"spin": "1"}),
        ("openvino", "x.onnx", {"pin": "0", "streams": "1"}),
        ("torch-bf16", "m", {}),
    ]
    with pytest.raises(EdgeqError, match="expected KEY=VALUE"):
        parse_entries_full("ort-int8:spin", "m")


def test_backend_options_take_effect_and_bad_values_are_one_line() -> None:
    from edgeq import Runtime
    from edgeq.runtime.timing import available_cores

    rt = Runtime(INT8, backend="ort-int8", spin="1")
    assert rt.backend.spin is True and "spinning" in rt.describe()
    assert rt.backend.threads == available_cores()  # default: the cores this process may use
    assert Runtime(INT8, backend="ort-int8").backend.spin is False  # off by default
    with pytest.raises(EdgeqError, match=r"option spin='maybe' is not accepted"):
        Runtime(INT8, backend="ort-int8", spin="maybe")
    pytest.importorskip("openvino")
    ov = Runtime(INT8, backend="openvino", pin=True, threads=1)
    assert ov.backend.pin is True and "1 threads, pinned" in ov.describe()
    with pytest.raises(EdgeqError, match="option streams=0"):
        Runtime(INT8, backend="openvino", streams=0)


def test_interleaved_rounds_and_load(tmp_path: Path) -> None:
    rep = run_bench(
        "ort-int8,ort-int8:spin=1",
        BenchOptions(
            model=INT8, steps=6, per_round=2, warmup=1, scenes=3, cache=tmp_path, load=1, refine_rows=()
        ),
    )
    a, b = rep.rows
    assert rep.settings["rounds"] == 3 and rep.settings["load"] == 1
    assert a.steps == b.steps == 6 and a.loaded["steps"] == b.loaded["steps"] == 6
    ref = rep.rows[0]  # the one reference row: the first backend given
    assert ref.reference and not b.reference
    assert ref.ratio["median"] == 1.0 and ref.ratio["n"] == 3  # the reference against itself, per round
    assert a.ratio_to == b.ratio_to == ref.entry
    assert a.loaded["slowdown"]["n"] == 3 and a.loaded["tail"] == pytest.approx(
        a.loaded["p99_ms"] / a.loaded["median_ms"]
    )
    assert b.agreement == 1.0 and b.options == {"spin": "1"}
    assert a.min_ms <= a.median_ms <= a.p90_ms <= a.p99_ms and a.tail == pytest.approx(a.p99_ms / a.median_ms)
    m = rep.machine
    assert len(m["load_start"]) == 3 and len(m["load_end"]) == 3 and m["threads"] == m["usable_cores"]
    data = json.loads(write_json(rep, tmp_path / "r.json").read_text())
    assert "warning" in data and data["rows"][0]["loaded"]["slowdown"]["n"] == 3


def test_compare_two_runs(tmp_path: Path) -> None:
    rep = run_bench(
        "ort-fp32", BenchOptions(model=FP32, steps=2, per_round=1, warmup=0, scenes=2, cache=tmp_path)
    )
    old = write_json(rep, tmp_path / "old.json")
    data = json.loads(old.read_text())
    data["rows"][0]["median_ms"] *= 2.0  # the "new" run is twice as slow
    data["rows"][0]["p99_ms"] *= 3.0
    new = tmp_path / "new.json"
    new.write_text(json.dumps(data))
    text = format_compare(old, new)
    row = next(ln for ln in text.splitlines() if ln.startswith("ort-fp32"))
    assert row.split()[3] == "2.00" and row.split()[6] == "3.00"
    (tmp_path / "other.json").write_text(json.dumps({"rows": [{"entry": "x"}]}))
    with pytest.raises(EdgeqError, match="share no backend entry"):
        format_compare(old, tmp_path / "other.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(EdgeqError, match="is not JSON"):
        format_compare(old, tmp_path / "bad.json")


def test_headline_ratios() -> None:
    from edgeq.bench.run import BenchReport

    rep = run_bench(
        "ort-int8",
        BenchOptions(model=INT8, steps=1, warmup=0, scenes=1, cache=Path("unused"), refine_rows=()),
    )
    best = rep.rows[0]
    torch_row = type(best)(
        **{**best.__dict__, "backend": "torch", "entry": "torch", "median_ms": best.median_ms * 12.5}
    )
    vpg_row = type(best)(
        **{
            **best.__dict__,
            "backend": "vpg-loop",
            "entry": "vpg-loop@vpg",
            "median_ms": best.median_ms * 3000,
        }
    )
    h = headline(
        BenchReport([torch_row, vpg_row, best], rep.settings, rep.machine),
        {"gmacs_per_s": best.step_gmacs_per_s * 4},
    )
    assert (
        h["best"] == "ort-int8"
        and h["vs_torch_fp32"] == pytest.approx(12.5)
        and h["vs_vpg_loop"] == pytest.approx(3000)
    )
    assert h["share_of_int8_peak_step"] == pytest.approx(0.25)
    plain = "torch,torch-bf16,ort-fp32,vpg-loop@vpg,openvino,ort-int8"
    assert peer_backends(bf16=False) == plain
    assert peer_backends(bf16=True) == plain.replace("torch-bf16,", "torch-bf16,openvino-bf16,")
    assert peer_backends("openvino@a.onnx", bf16=False).endswith("vpg-loop@vpg,openvino@a.onnx")


def test_soak_reports_memory_and_drift(tmp_path: Path) -> None:
    from edgeq.bench.soak import SoakOptions, format_soak, soak

    r = soak(INT8, SoakOptions(240, backend="ort-int8", window=100, warmup=40))
    assert r["steps"] == 240 and len(r["windows"]) == 2  # 200 steps after warm-up, windows of 100
    assert r["rss_growth_mb"] == pytest.approx(r["rss_mb_end"] - r["rss_mb_after_warmup"])
    assert r["tail"] == pytest.approx(r["p99_ms"] / r["p50_ms"])
    assert r["p50_drift"] == pytest.approx(r["windows"][-1]["p50_ms"] / r["windows"][0]["p50_ms"])
    assert "RSS after warm-up" in format_soak(r)
    with pytest.raises(EdgeqError, match="soak steps 150 is not accepted"):
        soak(INT8, SoakOptions(150, window=100, warmup=10))


def test_cli_modes_and_errors(run_cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    code, out, err = run_cli(
        [
            "bench",
            INT8,
            "--backend",
            "ort-int8",
            "--steps",
            "2",
            "--warmup",
            "0",
            "--load",
            "65",
            "--cache",
            tmp_path,
        ]
    )
    assert code == 2 and "load 65 is not accepted" in err and len(err.strip().splitlines()) == 1
    code, out, err = run_cli(
        ["bench", "--backend", "ort-int8"]
    )  # --backend defaults to auto; a model is needed
    assert code == 2 and "give exactly one of MODEL" in err
    code, out, err = run_cli(["bench", "--soak", "300", "--backend", "ort-int8"])
    assert code == 2 and "--soak needs MODEL" in err
    code, out, err = run_cli(["bench", "--compare", INT8])
    assert code == 2 and "requires 2 arguments" in err
    code, out, err = run_cli(["bench", INT8, "--backend", "ort-int8", "--json", INT8])
    assert code == 2 and "is the input" in err and "never writes over a file it reads" in err
    code, out, err = run_cli(
        [
            "bench",
            INT8,
            "--backend",
            "ort-int8",
            "--steps",
            "2",
            "--warmup",
            "0",
            "--json",
            tmp_path / "a.json",
            "--cache",
            tmp_path,
        ]
    )
    assert code == 0 and "machine:" in out and (tmp_path / "a.json").is_file()
    code, out, err = run_cli(["bench", "--compare", tmp_path / "a.json", tmp_path / "a.json"])
    assert code == 0 and "new/old" in out


def test_auto_row_times_the_default_runtime(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """An ``auto`` row is the Runtime a user gets with backend="auto" (its backend and its path
    choice, refined INT8 or the twin alone), labelled with what it runs, not a copy of a named row."""
    from edgeq import Runtime

    # auto's rule order, nothing measured: two starts must not pick differently on close timings
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "off")

    options = BenchOptions(
        model=INT8, steps=2, per_round=1, warmup=0, scenes=2, cache=tmp_path, refine_rows=()
    )
    rep = run_bench("auto,ort-int8", options)
    auto, named = rep.rows
    with Runtime(INT8, backend="auto") as rt:
        want = f"auto ({rt.backend.name}, {rt.refine_mode.label})"
    assert auto.entry == want and auto.backend == "auto"
    assert named.entry == "ort-int8" and named.agreement is not None
