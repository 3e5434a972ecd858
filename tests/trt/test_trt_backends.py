"""The trt-* and torch2trt backends through the generic backend interface, on strict TensorRT mocks:
auto's fallback and its explanation, the Runtime on an engine, torch2trt's import failure on
TensorRT 11 and its saved module read with ``weights_only=True``."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from surface_mock import FakeCudart

from edgeq.data import SynthSource
from edgeq.errors import EdgeqError

pytest.importorskip("polygraphy", reason="polygraphy builds the engines (pip install 'edgeq[tensorrt]')")


def test_auto_falls_back_when_tensorrt_cannot_start_and_says_why(trt_world, tiny_qdq) -> None:
    from edgeq.runtime import Runtime, backends

    trt_world("10.3.0", cudart=FakeCudart(devices=0))
    assert backends.backend_info("trt-int8").available()  # importable: availability alone does not start it
    with Runtime(tiny_qdq) as rt:
        text = rt.describe()
        assert rt.step(*SynthSource(1, seed=3)[0]).primitive in ("push", "grasp")
    assert "auto chose openvino" in text or "auto chose ort-int8" in text
    assert "skipped trt-int8 (no CUDA device found" in text


def test_auto_runs_the_engine_through_the_generic_interface(trt_world, tiny_qdq) -> None:
    """What Runtime, bench and `edgeq compare --backend-b trt-int8` use: open_backend() + infer()."""
    from edgeq.runtime import Runtime, backends

    world = trt_world("8.5", qdq=True)
    backend, spec, _ = backends.open_backend("trt-int8", tiny_qdq)
    got = backend.infer({"heightmaps": np.zeros(backend.input_shape, dtype=np.float32)})
    out = got["q"]
    assert list(got) == ["q"] and out.shape == backend.output_shape and out.dtype == np.float32
    assert "TensorRT 8.5, Fake GPU, int8 explicit" in backend.describe()
    backend.close()
    assert (tiny_qdq.parent / "tiny-160.int8.trt-int8.engine.json").is_file()
    with Runtime(tiny_qdq) as rt:
        assert "auto chose trt-int8" in rt.describe()
        rt.step(*SynthSource(1, seed=3)[0])
    # infer() above, the probe run at load (batch 1 is refused before any copy, the K batch runs), the step
    assert world.context.execute_async_v3.call_count == 3
    assert world.builder.build_serialized_network.call_count == 1  # the second load reused the engine


def test_backends_explain_says_why_trt_cannot_start(trt_world, run_cli) -> None:
    trt_world("11.4.0.106", cudart=FakeCudart(devices=0))
    code, out, _ = run_cli(["backends", "--explain"])
    assert code == 0
    line = next(x for x in out.splitlines() if x.startswith("trt-int8"))
    assert "cannot start: no CUDA device found" in line
    assert "auto for an int8-qdq .onnx: tries trt-int8 > openvino > ort-int8; here it picks openvino" in out


def _fake_torch2trt(tmp_path, monkeypatch) -> None:
    """A torch2trt package that does at import what the real one does (subclass trt.IInt8Calibrator)."""
    pkg = tmp_path / "t2t" / "torch2trt"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(
        "import tensorrt as trt\n\n\nclass DatasetCalibrator(trt.IInt8Calibrator):\n    pass\n\n\n"
        "class TRTModule:\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path / "t2t"))
    monkeypatch.delitem(sys.modules, "torch2trt", raising=False)


def test_torch2trt_on_tensorrt_11_is_unavailable_in_one_line(
    trt_world, tmp_path, monkeypatch, run_cli
) -> None:
    pytest.importorskip("torch")
    from edgeq.runtime.backends.torch2trt_backend import probe

    trt_world("11.4.0.106")
    _fake_torch2trt(tmp_path, monkeypatch)
    why = probe()
    assert (
        why.startswith("torch2trt does not import with TensorRT 11.4.0.106 (AttributeError")
        and "\n" not in why
    )
    code, out, _ = run_cli(["backends"])
    line = next(x for x in out.splitlines() if x.startswith("torch2trt"))
    assert "available: no (torch2trt does not import with TensorRT 11.4.0.106" in line


def test_torch2trt_without_the_package_names_the_source(trt_world, monkeypatch) -> None:
    pytest.importorskip("torch")
    from edgeq.errors import MissingDependency
    from edgeq.runtime.backends.torch2trt_backend import _import_torch2trt

    trt_world("8.5")
    monkeypatch.setitem(sys.modules, "torch2trt", None)
    with pytest.raises(MissingDependency, match="from source: github.com/NVIDIA-AI-IOT/torch2trt"):
        _import_torch2trt()


class _Module:
    """What a torch2trt TRTModule's state_dict holds (torch2trt master: trt_module._on_state_dict)."""

    def __init__(self, engine: bytes) -> None:
        self.engine = engine

    def state_dict(self):
        return {
            "engine": bytearray(self.engine),
            "input_names": ["input_0"],
            "output_names": ["output_0"],
            "input_flattener": {"schema": [0]},
            "output_flattener": {"schema": [0]},
        }


def test_torch2trt_module_is_saved_with_the_engine_outside_the_pickle(tmp_path) -> None:
    torch = pytest.importorskip("torch")
    from edgeq.export.torch2trt import save_module
    from edgeq.runtime.backends.torch2trt_backend import Torch2TRTBackend, load_state

    engine = bytes(range(256)) * 4
    saved = tmp_path / "m.torch2trt-fp16.pth"
    facts = {
        "trt_version": "8.5.2.2",
        "device_name": "Xavier",
        "precision": "fp16",
        "source_sha256": "ab",
        "spec": {},
    }
    save_module(_Module(engine), saved, facts)
    assert (tmp_path / "m.torch2trt-fp16.engine").read_bytes() == engine
    raw = torch.load(
        str(saved), weights_only=True
    )  # no bytearray inside: loads on any torch with weights_only
    assert "engine" not in raw and raw["input_names"] == ["input_0"]
    state = load_state(saved)
    assert isinstance(state["engine"], bytearray) and bytes(state["engine"]) == engine
    assert Torch2TRTBackend._reusable(saved, facts)
    (tmp_path / "m.torch2trt-fp16.engine").write_bytes(engine[:-1])
    assert not Torch2TRTBackend._reusable(saved, facts)  # the engine changed: rebuild
    torch.save({"engine": bytearray(engine)}, str(saved))
    with pytest.raises(EdgeqError, match="not an edgeq torch2trt module"):
        load_state(saved)


def test_refine_twin_engine_takes_1_to_k_rotations(trt_world, tiny_onnx) -> None:
    """``build-engine --refine k``: the float twin's FP16 engine has a 1..K profile tuned for k, and
    the runner sets the context's input shape per batch, copying only n rotations each way."""
    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.runtime.trt.build import EngineOptions, build_engine, profile_shapes
    from edgeq.runtime.trt.engine_info import read_engine_info
    from edgeq.runtime.trt.runner import EngineRunner

    spec, _ = read_spec(tiny_onnx)
    assert profile_shapes(spec) == ((16, 4, 160, 160),) * 3
    assert profile_shapes(spec, 4) == ((1, 4, 160, 160), (4, 4, 160, 160), (16, 4, 160, 160))
    for bad in (0, 17, True):
        with pytest.raises(Exception, match="batch_opt="):
            profile_shapes(spec, bad)
    world = trt_world("8.5", in_shape=(-1, 4, 160, 160), out_shape=(-1, 2, 20, 20))
    engine = tiny_onnx.with_name("tiny-160.trt-fp16.engine")
    info = build_engine(tiny_onnx, engine, EngineOptions("fp16", batch_opt=4))
    assert info.batch_range == [1, 4, 16] and read_engine_info(engine).batch_range == [1, 4, 16]
    set_shapes = [
        tuple(tuple(a) for a in c[0][1:]) for p in world.profiles for c in p.set_shape.call_args_list
    ]
    assert (
        (1, 4, 160, 160),
        (4, 4, 160, 160),
        (16, 4, 160, 160),
    ) in set_shapes  # TensorRT's profile min/opt/max
    shapes = {"heightmaps": (16, 4, 160, 160), "q": (16, 2, 20, 20)}

    def set_shape(name, shape):  # type: ignore[no-untyped-def]
        shapes["heightmaps"], shapes["q"] = tuple(shape), (shape[0], 2, 20, 20)
        return True

    world.context.get_tensor_shape.side_effect = lambda n: shapes[n]
    world.context.set_input_shape.side_effect = set_shape
    runner = EngineRunner(engine, spec, "fp16")
    assert runner.dynamic
    out = runner.run(np.zeros((3, 4, 160, 160), np.float32))
    assert out.shape == (3, 2, 20, 20)
    assert world.context.set_input_shape.call_args[0] == ("heightmaps", (3, 4, 160, 160))
    copies = (
        [c for c in world.cudart.calls if c[0] == "cudaMemcpyAsync"] if hasattr(world.cudart, "calls") else []
    )
    if copies:  # the fake CUDA records its copies: n rotations each way, not K
        assert copies[-2][3] == 3 * 4 * 160 * 160 * 4 and copies[-1][3] == 3 * 2 * 20 * 20 * 4
    runner.run(np.zeros((3, 4, 160, 160), np.float32))
    assert world.context.set_input_shape.call_count == 2  # once at load (K), once for 3: not again
    with pytest.raises(Exception, match=r"takes a \(1\.\.16, 4, 160, 160\) batch"):
        runner.run(np.zeros((17, 4, 160, 160), np.float32))
    runner.close()
