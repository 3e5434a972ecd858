"""Real TensorRT on an NVIDIA GPU / Jetson: engines built from the committed tiny ONNX files agree
with ONNX Runtime, mismatched sidecars are refused, the calibration cache is reused and checked.

Needs only what ``runtimes/jetson-xavier-nx/README.md`` installs (TensorRT from JetPack,
polygraphy, onnxruntime, numpy): no torch, no onnx. Skipped without TensorRT or a CUDA device.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.tensorrt


@pytest.fixture(scope="module")
def gpu():
    pytest.importorskip("tensorrt", reason="TensorRT is not installed (JetPack / NVIDIA GPU only)")
    pytest.importorskip("polygraphy", reason="polygraphy is not installed (pip install polygraphy)")
    from edgeq.errors import EdgeqError
    from edgeq.runtime.trt import compat

    try:
        return compat.device_facts(0)
    except EdgeqError as e:
        pytest.skip(f"no usable CUDA device: {e}")


@pytest.fixture(scope="module")
def scenes():
    from conftest import FIXTURES

    data = np.load(FIXTURES / "scenes.npz")
    return list(zip(data["color"], data["depth"]))


def _ort(path, batch):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"heightmaps": batch}
    )[0]


@pytest.mark.parametrize(
    "precision, which, mode",
    [("fp16", "fp32", None), ("int8", "qdq", "explicit"), ("int8", "fp32", "implicit")],
)
def test_engine_agrees_with_onnxruntime(
    gpu, tiny_onnx, tiny_qdq, scenes, tmp_path, precision, which, mode
) -> None:
    import tensorrt as trt

    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.runtime.preprocess import Preprocessor
    from edgeq.runtime.trt import compat
    from edgeq.runtime.trt.build import EngineOptions, Int8Calibration, build_engine
    from edgeq.runtime.trt.runner import EngineRunner

    if mode == "implicit" and not compat.implicit_int8_available(compat.tensorrt_version(trt)):
        pytest.skip(f"TensorRT {trt.__version__} has no implicit INT8 (refusal tested in test_surfaces)")
    onnx_path = tiny_onnx if which == "fp32" else tiny_qdq
    spec = read_spec(onnx_path)[0]
    engine = tmp_path / f"{which}.{precision}.engine"
    info = build_engine(
        onnx_path, engine, EngineOptions(precision, mode), Int8Calibration(scenes if mode else None)
    )
    assert info.int8_mode == mode and (tmp_path / f"{engine.name}.json").is_file()
    if mode == "implicit":
        assert engine.with_suffix(".calib").stat().st_size > 0
    runner = EngineRunner(engine, spec, precision)
    batch = Preprocessor(spec)(*scenes[0])
    ref, got = _ort(onnx_path, batch), runner.run(batch)
    runner.close()
    span = float(ref.max() - ref.min())
    assert got.shape == ref.shape and np.abs(got - ref).mean() < 0.02 * span


def test_runtime_runs_an_engine_and_refuses_a_foreign_one(gpu, tiny_onnx, scenes, tmp_path) -> None:
    from edgeq.errors import EdgeqError
    from edgeq.runtime import Runtime
    from edgeq.runtime.trt.build import EngineOptions, build_engine

    engine = tmp_path / "rt.engine"
    build_engine(tiny_onnx, engine, EngineOptions("fp16"))
    with Runtime(engine, backend="trt-fp16") as rt:
        assert rt.step(*scenes[1]).primitive in ("push", "grasp")
    side = tmp_path / "rt.engine.json"
    facts = json.loads(side.read_text())
    side.write_text(json.dumps(dict(facts, trt_version="0.0.0")))
    with pytest.raises(EdgeqError, match="TensorRT 0.0.0 built it"):
        Runtime(engine, backend="trt-fp16")


def test_cache_is_reused_and_a_changed_one_refused(gpu, tiny_onnx, scenes, tmp_path) -> None:
    import tensorrt as trt

    from edgeq.errors import EdgeqError
    from edgeq.runtime.trt import compat
    from edgeq.runtime.trt.build import EngineOptions, Int8Calibration, build_engine

    if not compat.implicit_int8_available(compat.tensorrt_version(trt)):
        pytest.skip(f"TensorRT {trt.__version__} has no implicit INT8")
    engine, cache = tmp_path / "c.engine", tmp_path / "c.calib"
    build_engine(
        tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(heightmaps=scenes, cache=cache)
    )
    made = cache.read_bytes()
    info = build_engine(tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(cache=cache))
    assert info.calibration["reused"] and cache.read_bytes() == made
    cache.write_bytes(made + b"\n")
    with pytest.raises(EdgeqError, match="does not match its sidecar"):
        build_engine(tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(cache=cache))


def test_runner_per_call_overhead_is_small(gpu, tiny_onnx, tmp_path) -> None:
    """Prints EngineRunner.run vs a bare execute_async_v3 + sync on the real GPU (no speed assert)."""
    import time

    from edgeq.runtime.trt.build import EngineOptions, build_engine
    from edgeq.runtime.trt.runner import EngineRunner

    build_engine(tiny_onnx, tmp_path / "o.engine", EngineOptions("fp16"))
    r = EngineRunner(tmp_path / "o.engine")
    batch = np.zeros(r.in_shape, dtype=np.float32)
    for _ in range(20):
        r.run(batch)
    t = time.perf_counter()
    for _ in range(200):
        r.run(batch)
    full = (time.perf_counter() - t) / 200
    t = time.perf_counter()
    for _ in range(200):
        r.context.execute_async_v3(r.stream)
        r._sync(r.stream)
    bare = (time.perf_counter() - t) / 200
    r.close()
    print(
        f"\nEngineRunner.run {full * 1e3:.3f} ms, bare execute_async_v3+sync {bare * 1e3:.3f} ms on {gpu[0]}"
    )
