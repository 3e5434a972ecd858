"""`edgeq qat` end to end on a zoo checkpoint (a few steps), and `edgeq build-engine` without TensorRT."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from edgeq.data import SynthSource, write_heightmaps
from edgeq.runtime.onnx_meta import read_spec


@pytest.fixture(scope="module")
def qat_run(tmp_path_factory):
    """One short QAT run of fcn-80-5l on 2 synthetic heightmaps (distillation)."""
    from edgeq.cli.app import main
    from edgeq.models.checkpoint import init_checkpoint

    d = tmp_path_factory.mktemp("qat")
    ckpt = init_checkpoint(d / "m.pt", "fcn-80-5l", seed=0)
    src = SynthSource(2, seed=1)
    write_heightmaps(d / "data", [src[0], src[1]])
    out = d / "m.qat.onnx"
    main(
        [
            "qat",
            str(ckpt),
            "--distill",
            "--data",
            str(d / "data"),
            "--steps",
            "2",
            "--calib-images",
            "2",
            "-o",
            str(out),
        ]
    )
    return d, out


def test_qat_cli_writes_a_qdq_onnx_with_metadata_curve_and_summary(qat_run) -> None:
    import onnxruntime as ort

    d, out = qat_run
    spec, info = read_spec(out)
    assert spec.arch == "fcn-80-5l" and info["precision"] == "int8-qdq" and info["quantization"] == "qat"
    assert (
        info["qat"]["steps"] == 2
        and info["qat"]["objective"] == "distillation"
        and len(info["source_sha256"]) == 64
    )
    assert info["qat"]["margin_weight"] == 1.0 and info["qat"]["observer"] == "percentile"
    summary = json.loads(out.with_suffix(".qat.json").read_text())
    assert len(summary["losses"]) == 2 and out.with_suffix(".qat.png").read_bytes()[:4] == b"\x89PNG"
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    y = sess.run(None, {"heightmaps": np.zeros((16, 4, 80, 80), np.float32)})[0]
    assert y.shape == (16, 2, 20, 20) and np.isfinite(y).all()


def test_qat_onnx_runs_through_the_ort_int8_backend(qat_run) -> None:
    from edgeq.runtime import Runtime

    _, out = qat_run
    rt = Runtime(out, backend="ort-int8")
    src = SynthSource(1, seed=9)
    action = rt.step(*src[0])
    assert action.primitive in ("push", "grasp")


def test_qat_cli_needs_exactly_one_data_source(run_cli, qat_run) -> None:
    d, _ = qat_run
    code, _, err = run_cli(["qat", d / "m.pt", "-o", d / "x.onnx"])
    assert code == 2 and "exactly one data source" in err


def test_build_engine_cli_without_tensorrt_gives_the_install_hint(run_cli, qat_run, monkeypatch) -> None:
    _, out = qat_run
    monkeypatch.setitem(sys.modules, "tensorrt", None)
    code, _, err = run_cli(["build-engine", out, "--precision", "int8", "-o", out.with_suffix(".engine")])
    assert code == 2 and "pip install 'edgeq[tensorrt]'" in err
    code, _, err = run_cli(["build-engine", out, "--precision", "fp16"])
    assert code == 2 and "fp16 engine needs an fp32 ONNX" in err
    code, _, err = run_cli(["build-engine", out, "--precision", "int8", "--dla", "0"])
    assert code == 2 and "DLA takes no explicit" in err
    assert not out.with_suffix(".engine").exists()
