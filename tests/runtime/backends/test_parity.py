"""Every available backend computes the torch reference's Q maps on the same batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from edgeq.runtime import backends
from edgeq.runtime.preprocess import Preprocessor


@pytest.fixture(scope="module")
def batch_and_ref(tiny, spec, scenes):  # type: ignore[no-untyped-def]
    batch = Preprocessor(spec)(*scenes[3])
    with torch.no_grad():
        ref = tiny(torch.from_numpy(batch)).numpy()
    return batch, ref


@pytest.mark.parametrize("name, atol", [("ort-fp32", 1e-4), ("openvino", 1e-4)])
def test_fp32_backends_match_torch(name, atol, onnx_path, batch_and_ref) -> None:  # type: ignore[no-untyped-def]
    info = backends.backend_info(name)
    if not info.available():
        pytest.skip(f"{info.library} not installed")
    batch, ref = batch_and_ref
    be, _, _ = backends.create(name, onnx_path)
    out = be.infer(batch)
    assert out.shape == ref.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, atol=atol, rtol=1e-4)
    out2 = be.infer(batch)  # a second call: buffers are not shared between calls
    np.testing.assert_array_equal(out, out2)
    assert name in be.describe() and "fp32" in be.describe()


@pytest.mark.parametrize("name", ["ort-int8", "openvino"])
def test_int8_backends_close_to_torch(name, int8_path, batch_and_ref) -> None:  # type: ignore[no-untyped-def]
    info = backends.backend_info(name)
    if not info.available():
        pytest.skip(f"{info.library} not installed")
    batch, ref = batch_and_ref
    be, _, meta = backends.create(name, int8_path)
    assert meta["precision"] == "int8-qdq" and "int8" in be.describe()
    out = be.infer(batch)
    err = np.abs(out - ref).max() / np.abs(ref).max()
    assert err < 0.05, err  # INT8 rounding, but the same function


def test_vpg_loop_equals_batched_torch(tmp_path, scenes) -> None:  # type: ignore[no-untyped-def]
    from edgeq.models.checkpoint import init_checkpoint

    path = init_checkpoint(tmp_path / "m.pt", "fcn-80-5l", seed=2)
    batched, spec, _ = backends.create("torch", path)
    loop, _, _ = backends.create("vpg-loop", path)
    batch = Preprocessor(spec)(*scenes[0])
    np.testing.assert_allclose(loop.infer(batch), batched.infer(batch), atol=1e-4, rtol=1e-4)
    assert "vpg-loop" in loop.describe()


def test_input_checks(onnx_path, spec) -> None:  # type: ignore[no-untyped-def]
    from edgeq.errors import EdgeqError

    be, _, _ = backends.create("ort-fp32", onnx_path)
    with pytest.raises(EdgeqError, match="received input dtype float64; expected float32"):
        be.infer(np.zeros((16, 4, 160, 160)))
    with pytest.raises(
        EdgeqError, match=r"received input shape \(1, 4, 160, 160\); expected \(16, 4, 160, 160\)"
    ):
        be.infer(np.zeros((1, 4, 160, 160), dtype=np.float32))
