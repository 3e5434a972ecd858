"""Real TensorRT on an NVIDIA GPU / Jetson: engines built from edgeq ONNX files agree with ONNX
Runtime, mismatched sidecars are refused, and torch2trt round-trips. Skipped without them."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.tensorrt


@pytest.fixture(scope="module")
def trt_models(tmp_path_factory):
    pytest.importorskip("tensorrt", reason="TensorRT is not installed (JetPack / NVIDIA GPU only)")
    pytest.importorskip("pycuda.driver", reason="pycuda is not installed (pip install pycuda)")
    import torch
    from conftest_runtime import export_onnx
    from qat.conftest import TinyFCN

    from edgeq.data import SynthSource
    from edgeq.qat.export import export_qdq_onnx
    from edgeq.qat.finetune import QATConfig, prepare
    from edgeq.runtime.spec import ModelSpec

    d = tmp_path_factory.mktemp("trt")
    spec = ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))
    src = SynthSource(4, seed=2, size=spec.heightmap_size)
    scenes = [src[i] for i in range(4)]
    model = TinyFCN().eval()
    fp32 = export_onnx(model, spec, d / "m.onnx")
    qdq = export_qdq_onnx(prepare(model, spec, scenes, QATConfig(calib_images=4)), spec, d / "m.qdq.onnx", {})
    torch.manual_seed(0)
    return d, spec, scenes, fp32, qdq


def _ort(path, batch):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"heightmaps": batch})[0]


@pytest.mark.parametrize("precision, which, mode", [("fp16", "fp32", None), ("int8", "qdq", "explicit"), ("int8", "fp32", "implicit")])
def test_engine_agrees_with_onnxruntime(trt_models, precision, which, mode) -> None:
    from edgeq.runtime.preprocess import Preprocessor
    from edgeq.runtime.trt.runner import EngineRunner
    from edgeq.trt.build import build_engine

    d, spec, scenes, fp32, qdq = trt_models
    onnx_path = fp32 if which == "fp32" else qdq
    engine = d / f"{which}.{precision}.engine"
    info = build_engine(onnx_path, engine, precision, mode, calib_heightmaps=scenes)
    assert info.int8_mode == mode and (d / f"{which}.{precision}.engine.json").is_file()
    if mode == "implicit":
        assert engine.with_suffix(".calib").stat().st_size > 0
    runner = EngineRunner(engine, spec, precision)
    batch = Preprocessor(spec)(*scenes[0])
    ref, got = _ort(onnx_path, batch), runner.run(batch)
    runner.close()
    span = float(ref.max() - ref.min())
    assert got.shape == ref.shape and np.abs(got - ref).mean() < 0.02 * span


def test_runtime_runs_an_engine_and_refuses_a_foreign_one(trt_models) -> None:
    import json

    from edgeq.errors import EdgeqError
    from edgeq.runtime import Runtime
    from edgeq.trt.build import build_engine

    d, spec, scenes, fp32, _ = trt_models
    engine = d / "rt.engine"
    build_engine(fp32, engine, "fp16")
    with Runtime(engine, backend="trt-fp16") as rt:
        assert rt.step(*scenes[1]).primitive in ("push", "grasp")
    side = d / "rt.engine.json"
    facts = json.loads(side.read_text())
    side.write_text(json.dumps(dict(facts, trt_version="0.0.0")))
    with pytest.raises(EdgeqError, match="TensorRT 0.0.0 built it"):
        Runtime(engine, backend="trt-fp16")


@pytest.mark.torch2trt
def test_torch2trt_module_round_trips(tmp_path) -> None:
    pytest.importorskip("torch2trt", reason="torch2trt is not installed (Jetson / NVIDIA GPU only)")
    from edgeq.models.checkpoint import init_checkpoint
    from edgeq.runtime import Runtime

    ckpt = init_checkpoint(tmp_path / "m.pt", "fcn-80-5l")
    with Runtime(ckpt, backend="torch2trt") as rt:
        a = rt.step(*__import__("edgeq.data", fromlist=["SynthSource"]).SynthSource(1)[0])
    assert (tmp_path / "m.torch2trt-fp16.pth").is_file() and a.primitive in ("push", "grasp")
