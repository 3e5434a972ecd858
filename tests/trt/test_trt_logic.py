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
from edgeq.runtime.preprocess import Preprocessor
from edgeq.runtime.spec import ModelSpec
from edgeq.runtime.trt import compat
from edgeq.runtime.trt.engine_info import (
    EngineInfo,
    check_engine,
    read_engine_info,
    sidecar_path,
    write_engine_info,
)
from edgeq.trt.build import resolve_int8_mode
from edgeq.trt.calibrator import CalibrationBatches, read_cache, write_cache

SPEC = ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64))


@pytest.fixture(scope="module")
def scenes():
    src = SynthSource(3, seed=5, size=SPEC.heightmap_size)
    return [src[i] for i in range(3)]


def _info(**kw) -> EngineInfo:
    d = dict(trt_version="8.5.2.2", device_name="Xavier", compute_capability="7.2", precision="int8",
             int8_mode="implicit", dla_core=None, spec=SPEC.to_dict(), source_onnx_sha256="ab" * 32,
             edgeq_version="0.1.0", input_shape=[16, 4, 80, 80], calibration={"images": 3})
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
    check_engine(engine, back, trt_version="8.5.2.2", device_name="Xavier", compute_capability="7.2",
                 spec=SPEC, precision="int8")


@pytest.mark.parametrize(
    "facts, words",
    [
        ({"trt_version": "10.3.0"}, "TensorRT 8.5.2.2 built it, this is TensorRT 10.3.0"),
        ({"device_name": "NVIDIA H100", "compute_capability": "9.0"}, "compute 7.2"),
        ({"spec": ModelSpec(arch="tiny", input_size=80, heightmap_size=(64, 64), num_rotations=8)}, "num_rotations"),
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


def test_version_rules() -> None:
    assert compat.parse_version("8.5.2.2") == (8, 5, 2, 2)
    assert compat.parse_version("10.0.0b6") == (10, 0, 0)
    assert not compat.uses_tensor_api((8, 5, 2)) and compat.uses_tensor_api((10, 3))
    compat.check_supported((8, 5, 2))
    with pytest.raises(EdgeqError, match="too old"):
        compat.check_supported((8, 4, 3))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert not compat.warn_if_calibrator_deprecated((10, 0, 1))
        assert compat.warn_if_calibrator_deprecated((10, 1, 0))
    assert len(w) == 1 and "deprecated from TensorRT 10.1" in str(w[0].message)


def test_trt_backends_are_in_the_table_and_fail_with_the_install_hint(tmp_path, monkeypatch) -> None:
    from edgeq.runtime import backends
    from edgeq.runtime.backends.tensorrt_backend import TensorRTBackend

    for name in ("trt-fp16", "trt-int8"):
        row = backends.backend_info(name)
        assert row.extra == "tensorrt" and backends.get_backend(name) is TensorRTBackend
    monkeypatch.setitem(sys.modules, "tensorrt", None)  # as if TensorRT were not installed
    engine = tmp_path / "m.engine"
    engine.write_bytes(b"plan")
    write_engine_info(engine, _info())
    spec, facts = TensorRTBackend.read_spec(engine)  # the sidecar needs no TensorRT
    assert spec == SPEC and facts["int8_mode"] == "implicit"
    with pytest.raises(MissingDependency, match=r"pip install 'edgeq\[tensorrt\]'"):
        backends.create("trt-int8", engine)
    with pytest.raises(MissingDependency, match="tensorrt"):
        compat.import_tensorrt()


@pytest.mark.tensorrt
def test_real_tensorrt_imports_and_is_supported() -> None:
    trt = pytest.importorskip("tensorrt", reason="TensorRT is not installed (JetPack / NVIDIA GPU only)")
    compat.check_supported(compat.tensorrt_version(trt))
    assert compat.network_flags(trt, compat.tensorrt_version(trt)) in (0, 1 << int(trt.NetworkDefinitionCreationFlag.EXPLICIT_BATCH))
