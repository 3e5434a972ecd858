"""Every available backend computes the torch reference's Q maps on the same batch, through the
one runner interface: named feeds in, named outputs out."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from edgeq.errors import EdgeqError
from edgeq.runtime import backends
from edgeq.runtime.backends.base import q_maps
from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME
from edgeq.runtime.preprocess import Preprocessor


@pytest.fixture(scope="module")
def batch_and_ref(tiny, spec, scenes):  # type: ignore[no-untyped-def]
    batch = Preprocessor(spec)(*scenes[3])
    with torch.no_grad():
        ref = tiny(torch.from_numpy(batch)).numpy()
    return batch, ref


def _available(name: str) -> None:
    info = backends.backend_info(name)
    if not info.available():
        pytest.skip(f"{info.library} not installed")


@pytest.mark.parametrize("name, atol", [("ort-fp32", 1e-4), ("openvino", 1e-4)])
def test_fp32_backends_match_torch(name, atol, onnx_path, batch_and_ref) -> None:  # type: ignore[no-untyped-def]
    _available(name)
    batch, ref = batch_and_ref
    be, _, _ = backends.open_backend(name, onnx_path)
    out = be.infer({INPUT_NAME: batch})
    assert list(out) == [OUTPUT_NAME] and out[OUTPUT_NAME].shape == ref.shape
    assert out[OUTPUT_NAME].dtype == np.float32
    np.testing.assert_allclose(out[OUTPUT_NAME], ref, atol=atol, rtol=1e-4)
    out2 = q_maps(be, batch)  # a second call: buffers are not shared between calls
    np.testing.assert_array_equal(out[OUTPUT_NAME], out2)
    assert name in be.describe() and "fp32" in be.describe()


@pytest.mark.parametrize("name", ["ort-fp32", "openvino"])
def test_a_float_file_runs_its_float_layers_at_f32(name, onnx_path) -> None:  # type: ignore[no-untyped-def]
    """On every CPU, bf16 units or not (OpenVINO's own CPU default is bf16 where they exist): the
    precision in force, read back from the library, is f32; describe() and the table say so."""
    _available(name)
    be, _, _ = backends.open_backend(name, onnx_path)
    try:
        assert be.facts()["compute"] == "f32" and be.facts()["precision"] == "fp32"
        assert "float layers f32" in be.describe()
        if name == "openvino":
            from edgeq.runtime.backends.openvino_backend import precision_in_force

            assert precision_in_force(be.compiled) == "f32"
        else:
            assert be.session.get_session_options().intra_op_num_threads == be.threads
    finally:
        be.close()
    assert backends.backend_info(name).float_precision() == "f32"


@pytest.mark.parametrize("name", ["ort-int8", "openvino"])
def test_int8_backends_close_to_torch(name, int8_path, batch_and_ref) -> None:  # type: ignore[no-untyped-def]
    _available(name)
    batch, ref = batch_and_ref
    be, _, meta = backends.open_backend(name, int8_path)
    assert meta["precision"] == "int8-qdq" and "int8" in be.describe()
    assert be.facts()["compute"] == "f32"  # the float layers around the integer kernels
    out = q_maps(be, batch)
    err = np.abs(out - ref).max() / np.abs(ref).max()
    assert err < 0.05, err  # INT8 rounding, but the same function


def test_vpg_loop_equals_batched_torch(tmp_path, scenes) -> None:  # type: ignore[no-untyped-def]
    from edgeq.models.checkpoint import init_checkpoint

    path = init_checkpoint(tmp_path / "m.pt", "fcn-80-5l", seed=2)
    batched, spec, _ = backends.open_backend("torch", path)
    loop, _, _ = backends.open_backend("vpg-loop", path)
    batch = Preprocessor(spec)(*scenes[0])
    np.testing.assert_allclose(q_maps(loop, batch), q_maps(batched, batch), atol=1e-4, rtol=1e-4)
    assert "vpg-loop" in loop.describe()
    assert list(loop.infer({INPUT_NAME: batch})) == [OUTPUT_NAME]


def test_feed_checks(onnx_path, spec) -> None:  # type: ignore[no-untyped-def]
    be, _, _ = backends.open_backend("ort-fp32", onnx_path)
    with pytest.raises(EdgeqError, match="received input 'heightmaps' of dtype float64; expected float32"):
        q_maps(be, np.zeros((16, 4, 160, 160)))
    with pytest.raises(
        EdgeqError,
        match=r"received input 'heightmaps' of shape \(1, 4, 80, 80\); expected \(16, 4, 160, 160\)",
    ):
        q_maps(be, np.zeros((1, 4, 80, 80), dtype=np.float32))
    with pytest.raises(EdgeqError, match=r"received inputs \['x'\]; expected \['heightmaps'\]"):
        be.infer({"x": np.zeros((16, 4, 160, 160), dtype=np.float32)})
    with pytest.raises(EdgeqError, match=r"received inputs ndarray; expected \['heightmaps'\]"):
        be.infer(np.zeros((16, 4, 160, 160), dtype=np.float32))  # type: ignore[arg-type]
