"""``Runtime(position=...)``: the same action, placed by edgeq's rule or by VPG's own.

Reference: VPG main.py's primitive_position, transcribed here: x = col * res + x_min,
y = row * res + y_min, z = depth[row, col] + z_min (a push then goes to VPG's safe z, which
edgeq.runtime.target.vpg_position is tested for in test_target_vpg.py)."""

from __future__ import annotations

import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime import Runtime


def test_vpg_position_rule_on_the_runtime(onnx_path, scenes) -> None:  # type: ignore[no-untyped-def]
    with Runtime(onnx_path, backend="ort-fp32") as ours, Runtime(
        onnx_path, backend="ort-fp32", position="vpg"
    ) as vpg:
        for color, depth in scenes[:4]:
            a = ours.step(color, depth, previous=None)
            b = vpg.step(color, depth, previous=None)
            assert a.key() == b.key()  # the rule moves the target, never the decision
            ws, res = vpg.spec.workspace, vpg.spec.resolution
            row, col = b.pixel
            assert b.position[0] == pytest.approx(col * res + ws[0][0], abs=1e-9)
            assert b.position[1] == pytest.approx(row * res + ws[1][0], abs=1e-9)
            if b.primitive == "grasp":
                assert b.position[2] == pytest.approx(float(depth[row, col]) + ws[2][0], abs=1e-6)


def test_unknown_position_rule_is_one_line(onnx_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match="position 'centre' is not accepted") as e:
        Runtime(onnx_path, backend="ort-fp32", position="centre")
    assert "\n" not in str(e.value)
