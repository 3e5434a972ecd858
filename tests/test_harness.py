"""The suite's own instruments: the margin rule for decisions, and sessions at edgeq's precision."""

from __future__ import annotations

import numpy as np
import pytest
from decisions import assert_in_best_set, assert_margin, assert_same_decision, margin, tied_best


def _q(values) -> np.ndarray:  # type: ignore[no-untyped-def]
    q = np.zeros((2, 4, 3, 3), dtype=np.float32)
    for key, value in values.items():
        q[key] = value
    return q


def test_a_clear_decision_is_compared() -> None:
    q = _q({(1, 2, 0, 1): 0.9, (0, 1, 2, 2): 0.5})
    assert margin(q) == pytest.approx(0.4)
    assert_same_decision((1, 2, 0, 1), q, error=0.1)
    with pytest.raises(AssertionError, match="decided"):
        assert_same_decision((0, 1, 2, 2), q, error=0.1)


def test_a_tied_scene_is_refused() -> None:
    """Mirror rotations with equal Q (an object at the centre): no side of the tie is asserted."""
    q = _q({(1, 2, 1, 1): 0.7, (1, 0, 1, 1): 0.7})
    with pytest.raises(AssertionError, match="tie-free"):
        assert_same_decision((1, 2, 1, 1), q, error=1e-7)
    with pytest.raises(AssertionError, match="tie-free"):
        assert_margin(_q({(1, 2, 1, 1): 0.7, (1, 0, 1, 1): 0.7 - 1e-7}), error=1e-7)
    assert_in_best_set((1, 0, 1, 1), q, error=1e-7)
    assert_in_best_set((1, 2, 1, 1), q, error=1e-7)
    assert set(tied_best(q, 1e-7)) == {(1, 2, 1, 1), (1, 0, 1, 1)}
    with pytest.raises(AssertionError, match="below the best"):
        assert_in_best_set((0, 0, 0, 0), q, error=1e-7)


def test_the_second_best_rule_takes_the_margin_among_the_rest() -> None:
    """VPG's rule: a best that repeats the previous action yields the second best."""
    q = _q({(1, 2, 0, 1): 0.9, (0, 1, 2, 2): 0.5, (1, 3, 2, 0): 0.49})
    with pytest.raises(AssertionError, match="tie-free"):  # 0.5 vs 0.49 within 2 x 0.01
        assert_same_decision((0, 1, 2, 2), q, error=0.01, previous=(1, 2, 0, 1))
    assert_same_decision((0, 1, 2, 2), q, error=0.001, previous=(1, 2, 0, 1))


def test_raw_openvino_sessions_run_float_layers_at_f32(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """On a CPU with bf16 units OpenVINO's own default is bf16; the suite's sessions pin f32."""
    from sessions import openvino_compiled, openvino_precision

    from edgeq.runtime.backends.openvino_backend import compile_config

    assert compile_config(2)["INFERENCE_PRECISION_HINT"] == "f32"
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    node = helper.make_node("Relu", ["x"], ["y"])
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path = tmp_path / "relu.onnx"
    onnx.save(model, str(path))
    assert openvino_precision(openvino_compiled(path)) == "f32"
