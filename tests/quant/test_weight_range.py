"""edgeq calibrate's weights: 7-bit by default (no int16 pair can saturate on any CPU class), recorded."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from edgeq.quant.ptq import CalibrationOptions, calibrate
from edgeq.runtime.cpu import CLASSES, weight_bits


def _weight_ints(path: Path) -> np.ndarray:
    """Every int8 initializer that feeds a DequantizeLinear as its data (the quantized weights)."""
    m = onnx.load(str(path))
    init = {t.name: t for t in m.graph.initializer}
    vals = [
        numpy_helper.to_array(init[n.input[0]]).ravel()
        for n in m.graph.node
        if n.op_type == "DequantizeLinear"
        and n.input[0] in init
        and init[n.input[0]].data_type == onnx.TensorProto.INT8
    ]
    assert vals, "no int8 weights found"
    return np.concatenate(vals).astype(np.int64)


@pytest.mark.parametrize("reduce_range, limit", [(True, 64), (False, 127)])
def test_weight_range_and_metadata(fp32_model: Path, tmp_path: Path, reduce_range: bool, limit: int) -> None:
    model = tmp_path / "fcn.onnx"
    shutil.copy(fp32_model, model)
    opts = CalibrationOptions(
        images=2, heldout=0, method="minmax", target="cpu", refine=0, reduce_range=reduce_range
    )
    res = calibrate(model, "synth", opts, tmp_path / "q.int8.onnx")
    w = _weight_ints(res.path)
    # symmetric per-channel: each channel's largest |w| is the end of the range
    # (255 * 64 * 2 = 32640 <= 32767)
    assert np.abs(w).max() == limit
    c = res.info["calibration"]
    assert c["reduce_range"] is reduce_range and c["int8_class"] in CLASSES
    assert weight_bits(res.info) == (7 if reduce_range else 8)
    assert f"weights {c['weights']}" in res.describe() and f"int8 class {c['int8_class']}" in res.describe()
    assert CalibrationOptions().reduce_range is True  # the default: the same numbers on every CPU class
