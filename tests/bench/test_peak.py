"""The int8 peak model computes what it claims (checked with ONNX Runtime against numpy)."""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.bench.peak import ConvStack, conv_model


@pytest.mark.parametrize("activations", ["uint8", "int8"])
def test_conv_model_semantics(activations: str) -> None:
    ort = pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    blob = conv_model(ConvStack(batch=2, channels=4, size=5, kernel=3, layers=2), activations=activations)
    model = onnx.load_from_string(blob)
    w = [
        numpy_helper.to_array(t).astype(np.float64) * 0.01
        for t in model.graph.initializer
        if t.name.startswith("w") and t.name[1:].isdigit()
    ]
    x = np.random.default_rng(0).uniform(-1, 4, size=(2, 4, 5, 5)).astype(np.float32)
    lo, hi = (0, 255) if activations == "uint8" else (-128, 127)
    ref = x.astype(np.float64)
    for wi in w:  # quantize (round half to even, clamp), conv 3x3 pad 1, ReLU
        q = np.clip(np.rint(ref / 0.02), lo, hi) * 0.02
        p = np.pad(q, ((0, 0), (0, 0), (1, 1), (1, 1)))
        out = np.zeros_like(q)
        for dy in range(3):
            for dx in range(3):
                out += np.einsum("oc,nchw->nohw", wi[:, :, dy, dx], p[:, :, dy : dy + 5, dx : dx + 5])
        ref = np.maximum(out, 0.0)
    got = ort.InferenceSession(blob, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)


def test_int8_peak_runs() -> None:
    pytest.importorskip("openvino")
    from edgeq.bench.peak import int8_peak

    r = int8_peak(ConvStack(batch=1, channels=16, size=8, kernel=3, layers=2), repeats=2)
    assert r["macs"] == 2 * 1 * 8 * 8 * 16 * 16 * 9
    assert r["gmacs_per_s"] == pytest.approx(r["macs"] / (r["best_ms"] / 1e3) / 1e9)
    assert r["best_ms"] <= r["median_ms"]
