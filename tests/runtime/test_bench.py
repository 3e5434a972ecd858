"""edgeq bench: full steps per backend, agreement, JSON / PNG outputs, CLI errors (figures untested)."""

from __future__ import annotations

import json

import pytest

from edgeq.bench import format_table, parse_entries, run_bench, write_json, write_plot
from edgeq.bench.options import BenchOptions
from edgeq.errors import EdgeqError


def test_parse_entries() -> None:
    assert parse_entries("vpg-loop@vpg, torch,ort-int8", "fcn-160-4l") == [
        ("vpg-loop", "vpg"),
        ("torch", "fcn-160-4l"),
        ("ort-int8", "fcn-160-4l"),
    ]
    with pytest.raises(EdgeqError, match="did you mean 'ort-int8'"):
        parse_entries("ort-int9", "x")
    with pytest.raises(EdgeqError, match="at least one backend"):
        parse_entries(" , ", "x")


def test_bench_rows_outputs_and_agreement(onnx_path, int8_path, tmp_path) -> None:  # type: ignore[no-untyped-def]
    options = BenchOptions(model=onnx_path, steps=4, warmup=1, scenes=4, cache=tmp_path)
    report = run_bench("ort-fp32,ort-fp32", options)
    a, b = report.rows
    assert a.agreement is None and a.agreement_with is None
    assert b.agreement == 1.0 and b.agreement_with == "ort-fp32"  # deterministic: same decisions
    for r in report.rows:
        assert r.steps == 4 and len(r.actions) == 4
        assert 0 < r.inference_ms <= r.median_ms and 0 < r.inference_share <= 1
        assert r.outside_ms >= 0 and r.hz == pytest.approx(1000 / r.median_ms)
        assert r.precision == "fp32" and r.file_mb > 0
    text = format_table(report)
    assert "ort-fp32" in text and "median ms" in text
    j = write_json(report, tmp_path / "b.json")
    data = json.loads(j.read_text())
    assert [r["backend"] for r in data["rows"]] == ["ort-fp32", "ort-fp32"] and data["settings"]["steps"] == 4
    png = write_plot(report, tmp_path / "b.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_slow_backend_takes_fewer_steps(onnx_path, tmp_path) -> None:  # type: ignore[no-untyped-def]
    report = run_bench(
        "ort-fp32",
        BenchOptions(model=onnx_path, steps=6, warmup=2, steps_slow=2, slow_s=0.0, scenes=3, cache=tmp_path),
    )
    assert report.rows[0].steps == 2


def test_bench_needs_the_right_file(int8_path, tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match="needs a checkpoint"):
        run_bench("torch", BenchOptions(model=int8_path, steps=1, warmup=0, scenes=1, cache=tmp_path))
    with pytest.raises(EdgeqError, match="exactly one of model=PATH or arch=NAME"):
        run_bench("ort-fp32", BenchOptions(steps=1))
    report = run_bench(
        "ort-int8", BenchOptions(model=int8_path, steps=2, warmup=0, scenes=2, cache=tmp_path, refine_rows=())
    )
    assert report.rows[0].precision == "int8-qdq"


def test_bench_cli_errors(run_cli) -> None:  # type: ignore[no-untyped-def]
    code, out, err = run_cli(["bench", "--arch", "fcn-160-4l", "--backend", "ort-fp33"])
    assert (
        code == 2
        and err.startswith("error: unknown backend 'ort-fp33'")
        and len(err.strip().splitlines()) == 1
    )
    code, out, err = run_cli(["bench", "--arch", "fcn-999", "--backend", "ort-fp32"])
    assert code == 2 and "unknown model 'fcn-999'" in err
