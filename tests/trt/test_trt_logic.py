"""TensorRT path logic that needs no TensorRT: calibration batches, cache IO, engine sidecars,
version rules, and the install hint of the trt-* backends. Real-TensorRT tests are marked."""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest

from edgeq.data import SynthSource
from edgeq.errors import EdgeqError, MissingDependency
from edgeq.runtime.calib_batches import CalibrationBatches
from edgeq.runtime.preprocess import Preprocessor
from edgeq.runtime.spec import ModelSpec
from edgeq.runtime.trt import compat
from edgeq.runtime.trt.build import resolve_int8_mode
from edgeq.runtime.trt.calibrator import read_cache, write_cache
from edgeq.runtime.trt.engine_info import (
    EngineInfo,
    check_engine,
    read_engine_info,
    sidecar_path,
    write_engine_info,
)

SPEC = ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))


@pytest.fixture(scope="module")
def scenes():
    src = SynthSource(3, seed=5, size=SPEC.heightmap_size)
    return [src[i] for i in range(3)]


def _info(**kw) -> EngineInfo:
    d = dict(
        trt_version="8.5.2.2",
        device_name="Xavier",
        compute_capability="7.2",
        precision="int8",
        int8_mode="implicit",
        dla_core=None,
        spec=SPEC.to_dict(),
        source_onnx_sha256="ab" * 32,
        edgeq_version="0.1.0",
        input_shape=[16, 4, 80, 80],
        calibration={"images": 3},
    )
    d.update(kw)
    return EngineInfo(**d)


def test_calibration_batches_are_the_preprocessor_batches_in_order_and_reset(scenes) -> None:
    pre = Preprocessor(SPEC)
    batches = CalibrationBatches(scenes, pre)
    assert len(batches) == 3 and batches.batch_shape == (16, 4, 80, 80)
    got = [batches.next_batch().copy() for _ in range(3)]
    assert batches.next_batch() is None  # exhausted: TensorRT's signal that calibration is done
    for b, scene in zip(got, scenes):
        assert b.dtype == np.float32 and b.shape == (16, 4, 80, 80)
        assert np.array_equal(b, pre(*scene))
    batches.reset()
    assert np.array_equal(batches.next_batch(), got[0])
    assert [np.array_equal(a, b) for a, b in zip(batches, got)] == [True] * 3  # iter restarts too
    assert len(CalibrationBatches(scenes, pre, limit=2)) == 2


def test_calibration_batches_refuse_bad_sources(scenes) -> None:
    pre = Preprocessor(SPEC)
    with pytest.raises(EdgeqError, match="sequence"):
        CalibrationBatches(iter(scenes), pre)
    with pytest.raises(EdgeqError, match="no calibration heightmaps"):
        CalibrationBatches([], pre)
    with pytest.raises(EdgeqError, match="count 0"):
        CalibrationBatches(scenes, pre, limit=0)


def test_calibration_cache_round_trips_bytes_verbatim(tmp_path) -> None:
    path = tmp_path / "model.calib"
    assert read_cache(path) is None and read_cache(None) is None
    data = b"TRT-8502-EntropyCalibration2\nheightmaps: 3c010a14\n\x00\xff"
    write_cache(path, data)
    assert path.read_bytes() == data and read_cache(path) == data
    write_cache(path, memoryview(b"x" * 7))  # buffer objects (TensorRT's capsule) are accepted
    assert read_cache(path) == b"x" * 7
    assert [p.name for p in tmp_path.iterdir()] == ["model.calib"]  # no temp files left behind
    with pytest.raises(EdgeqError, match="empty calibration cache"):
        write_cache(path, b"")


def test_engine_sidecar_round_trips(tmp_path) -> None:
    engine = tmp_path / "m.engine"
    engine.write_bytes(b"plan")
    info = _info()
    assert write_engine_info(engine, info) == sidecar_path(engine) == tmp_path / "m.engine.json"
    back = read_engine_info(engine)
    assert back == info and back.model_spec == SPEC and back.backend_name == "trt-int8"
    check_engine(
        engine,
        back,
        trt_version="8.5.2.2",
        device_name="Xavier",
        compute_capability="7.2",
        spec=SPEC,
        precision="int8",
    )


@pytest.mark.parametrize(
    "facts, words",
    [
        ({"trt_version": "10.3.0"}, "TensorRT 8.5.2.2 built it, this is TensorRT 10.3.0"),
        ({"device_name": "NVIDIA H100", "compute_capability": "9.0"}, "compute 7.2"),
        (
            {"spec": ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64), num_rotations=8)},
            "num_rotations",
        ),
        ({"precision": "fp16"}, "use backend 'trt-int8'"),
    ],
)
def test_mismatched_engine_is_refused_in_one_line(tmp_path, facts, words) -> None:
    engine = tmp_path / "m.engine"
    engine.write_bytes(b"plan")
    with pytest.raises(EdgeqError) as e:
        check_engine(engine, _info(), **facts)
    msg = str(e.value)
    assert words in msg and "\n" not in msg and "edgeq build-engine" in msg


def test_sidecar_errors(tmp_path) -> None:
    engine = tmp_path / "m.engine"
    with pytest.raises(EdgeqError, match="does not exist"):
        read_engine_info(engine)
    engine.write_bytes(b"plan")
    with pytest.raises(EdgeqError, match="no sidecar"):
        read_engine_info(engine)
    sidecar_path(engine).write_text(json.dumps({"format": "other"}))
    with pytest.raises(EdgeqError, match="not an edgeq engine sidecar"):
        read_engine_info(engine)
    with pytest.raises(EdgeqError, match="precision 'int4'"):
        _info(precision="int4")
    with pytest.raises(EdgeqError, match="int8 mode"):
        _info(int8_mode=None)


def test_precision_mode_and_dla_rules() -> None:
    assert resolve_int8_mode("fp16", None, "fp32", None) is None
    assert resolve_int8_mode("int8", None, "int8-qdq", None) == "explicit"
    assert resolve_int8_mode("int8", None, "fp32", 0) == "implicit"
    with pytest.raises(EdgeqError, match="DLA takes no explicit"):
        resolve_int8_mode("int8", "explicit", "int8-qdq", 0)
    with pytest.raises(EdgeqError, match="explicit INT8 needs a QDQ"):
        resolve_int8_mode("int8", "explicit", "fp32", None)
    with pytest.raises(EdgeqError, match="already QDQ"):
        resolve_int8_mode("int8", "implicit", "int8-qdq", None)
    with pytest.raises(EdgeqError, match="fp16 engine needs an fp32"):
        resolve_int8_mode("fp16", None, "int8-qdq", None)
    with pytest.raises(EdgeqError, match="precision 'bf16'"):
        resolve_int8_mode("bf16", None, "fp32", None)


@pytest.mark.parametrize(
    "version, precision, mode, want",
    [
        ((8, 5, 2, 2), "fp16", None, (False, True, False, False, False)),
        ((8, 5, 2, 2), "int8", "explicit", (False, True, True, False, False)),
        ((8, 5, 2, 2), "int8", "implicit", (False, True, True, False, True)),
        ((10, 11, 0), "int8", "explicit", (False, True, True, False, False)),
        ((10, 12, 0), "fp16", None, (True, False, False, True, False)),  # flags deprecated: strongly typed
        ((10, 12, 0), "int8", "explicit", (True, False, False, False, False)),
        ((10, 16, 1), "int8", "implicit", (False, True, True, False, True)),  # deprecated, still there
        ((11, 4, 0), "fp16", None, (True, False, False, True, False)),
    ],
)
def test_build_plan_per_version(version, precision, mode, want) -> None:
    from edgeq.runtime.trt.build import plan_build

    p = plan_build(version, precision, mode)
    assert (p.strongly_typed, p.fp16_flag, p.int8_flag, p.convert_fp16, p.calibrate) == want
    assert (p.notice is not None) == (mode == "implicit" and version >= (10, 1))


def test_version_rules() -> None:
    from edgeq.runtime.trt.build import plan_build

    assert compat.parse_version("8.5.2.2") == (8, 5, 2, 2)
    assert compat.parse_version("10.0.0b6") == (10, 0, 0)
    compat.check_supported((8, 5, 2))
    compat.check_supported((11, 4, 0, 106))
    with pytest.raises(EdgeqError, match="too old; edgeq supports TensorRT 8.5 to 11.x"):
        compat.check_supported((8, 4, 3))
    with pytest.raises(EdgeqError, match="12.0 is newer than edgeq knows"):
        compat.check_supported((12, 0))
    with pytest.raises(EdgeqError) as e:
        plan_build((11, 0, 0), "int8", "implicit")
    msg = str(e.value)
    assert (
        "TensorRT 11.0.0" in msg and "explicit INT8" in msg and "edgeq calibrate" in msg and "\n" not in msg
    )
    assert compat.implicit_int8_notice((10, 0, 1)) is None and "10.1" in compat.implicit_int8_notice(
        (10, 1, 0)
    )


def test_notices_are_printed_not_hidden_warnings(capsys) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a DeprecationWarning would raise here
        compat.notice(compat.implicit_int8_notice((10, 3, 0)))
    assert "deprecated from TensorRT 10.1" in capsys.readouterr().err


def test_a_broken_tensorrt_install_is_one_line(tmp_path, monkeypatch) -> None:
    pkg = tmp_path / "tensorrt"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("raise OSError('libnvinfer.so.10: cannot open shared object file')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "tensorrt", raising=False)
    with pytest.raises(EdgeqError) as e:
        compat.import_tensorrt()
    assert "libnvinfer.so.10" in str(e.value) and "\n" not in str(e.value)


def test_cuda_without_a_device_or_library_is_one_line(monkeypatch) -> None:
    from surface_mock import FakeCudart

    with pytest.raises(EdgeqError, match="no CUDA device found"):
        compat.CudaDevice(0, FakeCudart(devices=0))
    with pytest.raises(EdgeqError, match="CUDA device 3 does not exist; this machine has 1"):
        compat.CudaDevice(3, FakeCudart())
    dev = compat.CudaDevice(0, FakeCudart(name=b"Xavier", cc=(7, 2)))
    assert (dev.name, dev.compute_capability) == ("Xavier", "7.2")
    pytest.importorskip("polygraphy")
    import polygraphy.cuda.cuda as pg_cuda

    def no_lib():
        raise OSError("libcudart.so: cannot open shared object file")

    monkeypatch.setattr(pg_cuda, "G_CUDA", None)
    monkeypatch.setattr(pg_cuda, "Cuda", no_lib)
    with pytest.raises(EdgeqError, match="no CUDA runtime library"):
        compat.load_cudart()


def test_cache_sidecar_refuses_changed_or_foreign_caches(tmp_path) -> None:
    from edgeq.runtime.trt.calibrator import check_cache, write_cache_facts

    cache = tmp_path / "m.calib"
    write_cache(cache, b"TRT-8502-EntropyCalibration2\n")
    with pytest.raises(EdgeqError, match="has no sidecar"):
        check_cache(cache)
    write_cache_facts(cache, {"trt_version": "8.5.2.2", "device_name": "Xavier"})
    assert check_cache(cache, trt_version="8.5.2.2")["device_name"] == "Xavier"
    with pytest.raises(EdgeqError, match="made elsewhere \\(trt_version is '8.5.2.2', here '10.3.0'\\)"):
        check_cache(cache, trt_version="10.3.0")
    cache.write_bytes(b"TRT-8502-EntropyCalibration2\nx\n")
    with pytest.raises(EdgeqError, match="does not match its sidecar"):
        check_cache(cache)


def test_trt_backends_are_in_the_table_and_fail_with_the_install_hint(tmp_path, monkeypatch) -> None:
    from edgeq.runtime import backends
    from edgeq.runtime.backends.tensorrt_backend import TensorRTBackend

    for name in ("trt-fp16", "trt-int8"):
        row = backends.backend_info(name)
        assert row.extra == "tensorrt" and backends.backend_info(name).load_class() is TensorRTBackend
    monkeypatch.setitem(sys.modules, "tensorrt", None)  # as if TensorRT were not installed
    engine = tmp_path / "m.engine"
    engine.write_bytes(b"plan")
    write_engine_info(engine, _info())
    spec, facts = TensorRTBackend.read_spec(engine)  # the sidecar needs no TensorRT
    assert spec == SPEC and facts["int8_mode"] == "implicit"
    with pytest.raises(MissingDependency, match=r"pip install 'edgeq\[tensorrt\]'"):
        backends.open_backend("trt-int8", engine)
    with pytest.raises(MissingDependency, match="tensorrt"):
        compat.import_tensorrt()


@pytest.mark.tensorrt
def test_real_tensorrt_imports_and_is_supported() -> None:
    trt = pytest.importorskip("tensorrt", reason="TensorRT is not installed (JetPack / NVIDIA GPU only)")
    version = compat.tensorrt_version(trt)
    compat.check_supported(version)
    assert hasattr(trt.IExecutionContext, "execute_async_v3")  # the runner's only execute call
    assert hasattr(trt.BuilderFlag, "FP16") == (version < (11, 0))


def test_cuda_device_through_ctypes_on_a_compiled_stand_in(tmp_path) -> None:
    """edgeq's ctypes signatures on a real shared library (a few-line libcudart stand-in)."""
    import shutil
    import subprocess

    from runner_overhead import NOOP_CUDART

    if shutil.which("cc") is None:
        pytest.skip("no C compiler")
    (tmp_path / "c.c").write_text(NOOP_CUDART)
    lib = tmp_path / "libcudart_standin.so"
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(lib), str(tmp_path / "c.c")], check=True)
    dev = compat.CudaDevice(0, compat.open_cudart(str(lib)))
    assert (dev.name, dev.compute_capability) == ("stand-in", "8.7")
    ptr = dev.malloc(1 << 20)
    stream = dev.stream()
    assert ptr and stream == 0x5000
    dev.free(ptr)
    dev.destroy_stream(stream)
