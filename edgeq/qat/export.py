"""Write a :class:`~edgeq.qat.model.QATNet` as a QDQ ONNX model with the edgeq metadata.

The graph is written directly from the QAT layers (``onnx.helper``), so every number in it is
the one the fake-quant torch model used:

- activation input of every quantized conv: ``QuantizeLinear -> DequantizeLinear`` with the
  layer's per-tensor scale and zero point (int8 symmetric: zero point 0; or uint8 affine);
- weights: float initializer ``-> QuantizeLinear -> DequantizeLinear`` per output channel
  (``axis=0``), int8 symmetric, zero point 0 - the form NVIDIA's own QAT toolkit exports and
  TensorRT's explicit-precision mode expects (Q/DQ pairs, symmetric, on the conv inputs);
- conv with its float (BN-folded) bias, ReLU; the float head without Q/DQ unless quantized.

Opset 13 (per-channel DequantizeLinear), IR version 7, dynamic batch: readable by ONNX Runtime,
OpenVINO and TensorRT >= 8.5 (JetPack 5.1). ``edgeq.info`` precision is ``int8-qdq`` (so the
``ort-int8``, ``openvino`` and ``trt-int8`` backends take it) with ``quantization: "qat"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Union

import numpy as np
import torch

from ..fileio import atomic_path
from ..runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, metadata_props
from ..runtime.spec import ModelSpec
from .fakequant import WEIGHT_RANGE, weight_scales
from .model import QATNet

OPSET = 13
IR_VERSION = 7
PRECISION = "int8-qdq"  # what edgeq's INT8 backends run; "quantization": "qat" says how it was made


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def build_qdq_graph(net: QATNet, spec: ModelSpec, info: Dict[str, Any]) -> Any:
    """The ``onnx.ModelProto`` of ``net`` (calibrated) with edgeq metadata ``spec`` / ``info``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes: List[Any] = []
    inits: List[Any] = []
    x = INPUT_NAME
    for i, layer in enumerate(net.layers):
        p = f"l{i}"
        w_name = f"{p}.weight"
        inits.append(numpy_helper.from_array(_np(layer.weight).astype(np.float32), w_name))
        inits.append(numpy_helper.from_array(_np(layer.bias).astype(np.float32), f"{p}.bias"))
        conv_in, conv_w = x, w_name
        if layer.quantize:
            scale, zero = layer.act_quant.qparams()
            zdt = np.int8 if layer.act_quant.dtype == "int8" else np.uint8
            inits.append(numpy_helper.from_array(np.array(scale, dtype=np.float32), f"{p}.x_scale"))
            inits.append(numpy_helper.from_array(np.array(zero, dtype=zdt), f"{p}.x_zero"))
            nodes.append(
                helper.make_node(
                    "QuantizeLinear", [x, f"{p}.x_scale", f"{p}.x_zero"], [f"{p}.xq"], name=f"{p}.quant_x"
                )
            )
            nodes.append(
                helper.make_node(
                    "DequantizeLinear",
                    [f"{p}.xq", f"{p}.x_scale", f"{p}.x_zero"],
                    [f"{p}.xdq"],
                    name=f"{p}.dequant_x",
                )
            )
            ws = _np(weight_scales(layer.weight)).reshape(-1).astype(np.float32)
            inits.append(numpy_helper.from_array(ws, f"{p}.w_scale"))
            inits.append(numpy_helper.from_array(np.zeros(ws.shape, dtype=np.int8), f"{p}.w_zero"))
            nodes.append(
                helper.make_node(
                    "QuantizeLinear",
                    [w_name, f"{p}.w_scale", f"{p}.w_zero"],
                    [f"{p}.wq"],
                    name=f"{p}.quant_w",
                    axis=0,
                )
            )
            nodes.append(
                helper.make_node(
                    "DequantizeLinear",
                    [f"{p}.wq", f"{p}.w_scale", f"{p}.w_zero"],
                    [f"{p}.wdq"],
                    name=f"{p}.dequant_w",
                    axis=0,
                )
            )
            conv_in, conv_w = f"{p}.xdq", f"{p}.wdq"
        k = int(layer.weight.shape[-1])
        out = f"{p}.conv" if layer.relu else OUTPUT_NAME
        nodes.append(
            helper.make_node(
                "Conv",
                [conv_in, conv_w, f"{p}.bias"],
                [out],
                name=f"{p}.conv",
                kernel_shape=[k, k],
                strides=list(layer.stride),
                pads=list(layer.padding) * 2,
            )
        )
        if layer.relu:
            nodes.append(helper.make_node("Relu", [out], [f"{p}.relu"], name=f"{p}.relu"))
            out = f"{p}.relu"
        x = out
    R, o = spec.input_size, spec.output_size
    graph = helper.make_graph(
        nodes,
        f"edgeq-{spec.arch}-qat",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", 4, R, R])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", 2, o, o])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="edgeq")
    model.ir_version = IR_VERSION
    full_info = dict(
        info,
        precision=PRECISION,
        quantization="qat",
        input_name=INPUT_NAME,
        output_name=OUTPUT_NAME,
        weights=f"int8 per-channel symmetric [{WEIGHT_RANGE[0]}, {WEIGHT_RANGE[1]}]",
        activations=_act_summary(net),
    )
    helper.set_model_props(model, metadata_props(spec, full_info))
    onnx.checker.check_model(model)
    return model


def _act_summary(net: QATNet) -> str:
    qs = net.quantizers()
    if not qs:
        return "float"
    q = qs[0]
    kind = "int8 symmetric" if q.dtype == "int8" else "uint8 affine"
    return f"{kind} per-tensor, observer {q.observer}" + (" + ema" if q.ema else "")


def export_qdq_onnx(net: QATNet, spec: ModelSpec, path: Union[str, Path], info: Dict[str, Any]) -> Path:
    """Write the QDQ ONNX of ``net`` to ``path`` atomically."""
    import onnx

    model = build_qdq_graph(net, spec, info)
    path = Path(path)
    with atomic_path(path) as tmp:
        onnx.save(model, str(tmp))
    return path
