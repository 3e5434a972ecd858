"""edgeq's real build, calibrate and run code against strict mocks of each recorded TensorRT API.

Each ``surfaces/<version>.json`` (``make trt-surfaces``: the real binding wheels, 8.5 from its
sources) becomes a ``tensorrt`` module of exactly that version's names (``surface_mock``), and
Polygraphy and edgeq run on it unchanged. A name a version lacks raises, so these tests fail
when edgeq (or the Polygraphy path it takes) uses one. They check names, call shapes and the
version paths (flags vs strongly typed, calibrator vs refusal, tensor API), not numerics: the
CUDA side is host memory and the "engine" copies what the test tells it to.
"""

from __future__ import annotations

import ctypes
import json

import numpy as np
import pytest
from surface_mock import FakeCudart, load_surface, versions

from edgeq.data import SynthSource
from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.runtime.preprocess import Preprocessor
from edgeq.runtime.trt import compat
from edgeq.runtime.trt.build import EngineOptions, Int8Calibration, build_engine
from edgeq.runtime.trt.calibrator import cache_sidecar_path
from edgeq.runtime.trt.engine_info import read_engine_info

pytest.importorskip("polygraphy", reason="polygraphy builds the engines (pip install 'edgeq[tensorrt]')")

VERSIONS = versions()
SHAPE = (16, 4, 160, 160)


def _v(version: str) -> tuple:
    return compat.parse_version(version)


def _weak(version: str) -> bool:
    return not compat.strongly_typed(_v(version))


def test_every_supported_line_is_recorded() -> None:
    assert {"8.5", "8.6.1", "10.0.1", "10.3.0", "10.16.1.11", "11.4.0.106"} <= set(VERSIONS)
    assert load_surface("8.5")["from"] == "sources" and load_surface("10.3.0")["from"].startswith("wheel")


@pytest.mark.parametrize("version", VERSIONS)
def test_fp16_engine_build_path(version, trt_world, tiny_onnx, tmp_path) -> None:
    if not _weak(version):
        pytest.importorskip("onnx", reason="the fp16 copy for strongly typed TensorRT needs onnx (toolchain)")
    world = trt_world(version)
    info = build_engine(tiny_onnx, tmp_path / "m.engine", EngineOptions("fp16"))
    trt = world.trt
    network_flags = world.builder.create_network.call_args.kwargs["flags"]
    if _v(version) < (10, 0):
        assert network_flags & (1 << int(trt.NetworkDefinitionCreationFlag.EXPLICIT_BATCH))
    if _weak(version):
        assert world.flags() == ["FP16"]
        assert tiny_onnx.read_bytes() == world.parser.parse.call_args.args[0]
    else:  # strongly typed from 10.12: precision from an fp16 copy of the ONNX, no flags
        assert world.flags() == [] and network_flags == 1 << int(
            trt.NetworkDefinitionCreationFlag.STRONGLY_TYPED
        )
        assert b"edgeq_input_to_fp16" in world.parser.parse.call_args.args[0]
    (profile,) = world.profiles
    profile.set_shape.assert_called_once_with("heightmaps", SHAPE, SHAPE, SHAPE)
    assert world.pools == {trt.MemoryPoolType.WORKSPACE: 1 << 30}
    assert (tmp_path / "m.engine").read_bytes() == b"edgeq-mock-plan"
    back = read_engine_info(tmp_path / "m.engine")
    assert back == info and (back.trt_version, back.device_name, back.compute_capability) == (
        version,
        "Fake GPU",
        "8.7",
    )


@pytest.mark.parametrize("version", VERSIONS)
def test_explicit_int8_build_path(version, trt_world, tiny_qdq, tmp_path) -> None:
    world = trt_world(version, qdq=True)
    info = build_engine(tiny_qdq, tmp_path / "q.engine", EngineOptions("int8"))
    assert info.int8_mode == "explicit" and info.calibration == {}
    assert world.flags() == (["FP16", "INT8"] if _weak(version) else [])
    if hasattr(world.config, "int8_calibrator"):
        assert world.config.int8_calibrator is None


def _emulate_calibration(world, record):
    """build_serialized_network as TensorRT does it with a calibrator: cache, else batches, then write."""

    def build(network, config):
        cal = config.int8_calibrator
        cached = cal.read_calibration_cache()
        if cached is None:
            n = int(np.prod(SHAPE))
            while True:
                ptrs = cal.get_batch(["heightmaps"])
                if not ptrs:
                    break
                record.append(
                    np.ctypeslib.as_array((ctypes.c_float * n).from_address(ptrs[0])).reshape(SHAPE).copy()
                )
            cal.write_calibration_cache(memoryview(b"TRT-CACHE\nheightmaps: 3c010a14\n"))
        return b"edgeq-mock-plan"

    world.builder.build_serialized_network.side_effect = build


@pytest.mark.parametrize("version", VERSIONS)
def test_implicit_int8_calibrates_reuses_and_refuses(version, trt_world, tiny_onnx, tmp_path, capsys) -> None:
    src = SynthSource(3, seed=4)
    scenes = [src[i] for i in range(3)]
    world = trt_world(version)
    engine, cache = tmp_path / "c.engine", tmp_path / "c.calib"
    if _v(version) >= (11, 0):
        with pytest.raises(EdgeqError) as e:
            build_engine(
                tiny_onnx,
                engine,
                EngineOptions("int8", "implicit"),
                Int8Calibration(heightmaps=scenes, cache=cache),
            )
        msg = str(e.value)
        assert "TensorRT 11.4.0.106" in msg and "edgeq calibrate" in msg and "\n" not in msg
        assert not engine.exists() and not cache.exists()
        return
    batches = []
    _emulate_calibration(world, batches)
    info = build_engine(
        tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(heightmaps=scenes, cache=cache)
    )
    assert world.flags() == ["FP16", "INT8"]
    assert isinstance(world.config.int8_calibrator, world.trt.IInt8EntropyCalibrator2)
    world.config.set_calibration_profile.assert_called_once()
    pre = Preprocessor(load_spec(tiny_onnx))
    assert len(batches) == 3 and all(np.array_equal(b, pre(*s)) for b, s in zip(batches, scenes))
    assert cache.read_bytes() == b"TRT-CACHE\nheightmaps: 3c010a14\n"  # verbatim, for trtexec --calib
    assert info.calibration["images"] == 3 and not info.calibration["reused"]
    err = capsys.readouterr().err
    assert ("deprecated from TensorRT 10.1" in err) == (_v(version) >= (10, 1))
    batches.clear()
    info = build_engine(
        tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(cache=cache)
    )  # no data: reuse the cache
    assert batches == [] and info.calibration["reused"]
    side = json.loads(cache_sidecar_path(cache).read_text())
    cache.write_bytes(b"TRT-CACHE\nedited\n")
    with pytest.raises(EdgeqError, match="does not match its sidecar"):
        build_engine(tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(cache=cache))
    cache_sidecar_path(cache).write_text(
        json.dumps(dict(side, sha256=file_sha256(cache), device_name="Jetson Xavier NX"))
    )
    with pytest.raises(EdgeqError, match="made elsewhere.*Jetson Xavier NX"):
        build_engine(tiny_onnx, engine, EngineOptions("int8", "implicit"), Int8Calibration(cache=cache))
    build_engine(
        tiny_onnx,
        engine,
        EngineOptions("int8", "implicit"),
        Int8Calibration(heightmaps=scenes[:2], cache=cache),
    )  # data wins
    assert len(batches) == 2 and "will be replaced" in capsys.readouterr().err


def load_spec(path):
    from edgeq.runtime.onnx_meta import read_spec

    return read_spec(path)[0]


@pytest.mark.parametrize(
    "version", [v for v in VERSIONS if compat.implicit_int8_available(compat.parse_version(v))]
)
def test_dla_core_with_gpu_fallback(version, trt_world, tiny_onnx, tmp_path) -> None:
    world = trt_world(version, dla_cores=2)
    _emulate_calibration(world, [])
    scenes = [SynthSource(1, seed=1)[0]]
    build_engine(
        tiny_onnx,
        tmp_path / "d.engine",
        EngineOptions("int8", "implicit", dla_core=1),
        Int8Calibration(scenes),
    )
    assert world.config.default_device_type == world.trt.DeviceType.DLA and world.config.DLA_core == 1
    assert "GPU_FALLBACK" in world.flags()
    with pytest.raises(EdgeqError, match="DLA core 2 does not exist; this device has 2"):
        build_engine(
            tiny_onnx,
            tmp_path / "e.engine",
            EngineOptions("int8", "implicit", dla_core=2),
            Int8Calibration(scenes),
        )


@pytest.mark.parametrize("version", VERSIONS)
def test_runner_uses_the_tensor_api_only(version, trt_world, tiny_qdq, tmp_path) -> None:
    from edgeq.runtime.trt.runner import EngineRunner

    world = trt_world(version, qdq=True)
    build_engine(tiny_qdq, tmp_path / "r.engine", EngineOptions("int8"))
    runner = EngineRunner(tmp_path / "r.engine", precision="int8")
    ctx, cudart = world.context, world.cudart
    addr = {c.args[0]: c.args[1] for c in ctx.set_tensor_address.call_args_list}
    assert set(addr) == {"heightmaps", "q"}
    out_n = 16 * 2 * 20 * 20

    def execute(stream):  # the "engine": q[k] = mean of input rotation k, read from the device buffer
        x = np.ctypeslib.as_array(
            (ctypes.c_float * int(np.prod(SHAPE))).from_address(addr["heightmaps"])
        ).reshape(SHAPE)
        y = np.ctypeslib.as_array((ctypes.c_float * out_n).from_address(addr["q"])).reshape(16, 2, 20, 20)
        y[:] = x.mean(axis=(1, 2, 3))[:, None, None, None]
        return True

    ctx.execute_async_v3.side_effect = execute
    batch = np.random.default_rng(0).standard_normal(SHAPE).astype(np.float32)
    got = runner.run(batch)
    assert np.allclose(got[:, 0, 0, 0], batch.mean(axis=(1, 2, 3)), atol=1e-6)
    ctx.execute_async_v3.assert_called_once_with(runner.stream)
    assert cudart.calls[-3:] == ["h2d", "d2h", "sync"] or cudart.calls[-4:-1] == ["h2d", "d2h", "sync"]
    runner.close()
    assert cudart.buffers == {}
    world.engine.get_tensor_shape.side_effect = lambda n: (
        (-1, 4, 160, 160) if n == "heightmaps" else (16, 2, 20, 20)
    )
    EngineRunner(tmp_path / "r.engine").close()
    ctx.set_input_shape.assert_called_with("heightmaps", SHAPE)


@pytest.mark.parametrize("version", ["8.5", "11.4.0.106"])
def test_runner_refuses_a_foreign_engine(version, trt_world, tiny_qdq, tmp_path) -> None:
    from edgeq.runtime.trt.runner import EngineRunner

    trt_world(version, qdq=True)
    build_engine(tiny_qdq, tmp_path / "r.engine", EngineOptions("int8"))
    trt_world(version, cudart=FakeCudart(name=b"Jetson Xavier NX", cc=(7, 2)))
    with pytest.raises(
        EdgeqError, match=r"built on Fake GPU \(compute 8.7\), this is Jetson Xavier NX \(compute 7.2\)"
    ):
        EngineRunner(tmp_path / "r.engine")


def test_no_cuda_device_is_one_line_on_trt11(trt_world, tiny_qdq, run_cli) -> None:
    trt_world("11.4.0.106", cudart=FakeCudart(devices=0))
    code, _, err = run_cli(["build-engine", tiny_qdq, "--precision", "int8"])
    assert (
        code == 2 and "no CUDA device found" in err and "Traceback" not in err and "AttributeError" not in err
    )


@pytest.mark.parametrize(
    "version, cls, member, says",
    [
        ("10.3.0", "IExecutionContext", "execute_async_v3", "execute_async_v3"),
        (
            "8.5",
            "IBuilderConfig",
            "set_memory_pool_limit",
            "memory_pool_limits in CreateConfig is not available on TensorRT version 8.5",
        ),
    ],
)
def test_a_name_missing_from_the_surface_fails(
    version, cls, member, says, trt_world, tiny_onnx, tmp_path, monkeypatch
) -> None:
    """The mocks are strict: take one name out of a surface and edgeq's code path breaks."""
    import surface_mock

    from edgeq.runtime.trt.runner import EngineRunner

    real = surface_mock.load_surface

    def without(v):
        s = real(v)
        del s["classes"][cls]["members"][member]
        return s

    monkeypatch.setattr(surface_mock, "load_surface", without)
    trt_world(version)
    with pytest.raises((AttributeError, EdgeqError), match=says):
        build_engine(tiny_onnx, tmp_path / "x.engine", EngineOptions("fp16"))
        EngineRunner(tmp_path / "x.engine")


def test_cli_implicit_int8_per_version(trt_world, tiny_onnx, run_cli) -> None:
    """`edgeq build-engine --precision int8` on an fp32 ONNX: refused on 11, a visible notice on 10.x."""
    trt_world("11.4.0.106")
    code, _, err = run_cli(["build-engine", tiny_onnx, "--precision", "int8", "--calib-images", "2"])
    assert code == 2 and "implicit INT8 (calibration) does not exist in TensorRT 11.4.0.106" in err
    assert "edgeq calibrate" in err and "Traceback" not in err
    world = trt_world("10.3.0")
    _emulate_calibration(world, [])
    code, out, err = run_cli(["build-engine", tiny_onnx, "--precision", "int8", "--calib-images", "2"])
    assert code == 0 and "calibrated on 2 heightmaps" in out
    assert "edgeq: note: implicit INT8 (calibrator) is deprecated from TensorRT 10.1" in err
    assert "calibrating on synthetic tabletops" in err
    code, out, _ = run_cli(["build-engine", tiny_onnx, "--precision", "int8"])  # the cache is reused
    assert code == 0 and "(reused)" in out


@pytest.mark.parametrize("version", VERSIONS)
def test_cells_engine_build_and_run_path(version, trt_world, tmp_path) -> None:
    """``build-engine --refine``'s cells engine on every recorded API: one profile over all the
    inputs, set_input_shape per input, get_tensor_profile_shape; fp32 with TF32 cleared on every
    version (no FP16 flag, no fp16 copy from 10.12), so the mock's ONNX Runtime runs the fp32 graph."""
    pytest.importorskip("onnx", reason="the cells graph is made by the toolchain (onnx)")
    from cells_files import SPEC, deploy

    from edgeq.engine import build_cells_engine_cli, cells_engine_plan
    from edgeq.runtime.refine.cells import CellPlan
    from edgeq.runtime.refine.twin import read_cells_graph
    from edgeq.runtime.trt.runner import CellsEngineRunner

    files = deploy(tmp_path / "d")
    world = trt_world(version, onnx_engines=True)
    path, info = build_cells_engine_cli(cells_engine_plan(files["int8"]))
    assert world.flags() == [] and info.precision == "fp32"
    assert world.onnx.plans[path.read_bytes()]["model"] == files["cells"].read_bytes()  # no fp16 copy
    plan = CellPlan(read_cells_graph(files["cells"])[0])
    r = SPEC.input_size
    batch = np.random.default_rng(0).standard_normal((SPEC.num_rotations, 4, r, r)).astype(np.float32)
    feeds = plan.feeds(batch, np.array([[0, 0, 0], [3, 6, 6], [1, 2, 5]], dtype=np.intp))
    runner = CellsEngineRunner(path, SPEC)
    got = runner.run(feeds)
    runner.close()
    import onnxruntime as ort

    want = ort.InferenceSession(str(files["cells"]), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    tol = 1e-6 * float(np.abs(want).max())
    assert got.shape == (3, 2, 2, 2) and np.abs(got - want).max() <= tol
