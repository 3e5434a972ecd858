"""An fp16 copy of an fp32 edgeq ONNX, for strongly typed TensorRT (10.12+) FP16 engines.

A strongly typed network runs each layer in the type its tensors have, so FP16 comes from the
ONNX itself: every float32 initializer and ``Constant`` becomes float16, each graph input (one,
or a cells graph's crops and masks) is cast to float16 right after it and the output back to
float32 right before it (the engine's I/O stays float32, as the runner and the sidecar expect).
Inputs that ONNX requires in float32 (Resize's roi/scales) are kept. Needs the ``onnx`` library
(imported when called, ``edgeq[tools]``); the model is converted in memory.
"""

from __future__ import annotations

from typing import Dict, Set, Tuple

from ...errors import EdgeqError, MissingDependency

#: (op type, input index) pairs that must stay float32.
KEEP_FLOAT32: Set[Tuple[str, int]] = {("Resize", 1), ("Resize", 2), ("Upsample", 1)}


def to_fp16_bytes(model_bytes: bytes, name: str = "model") -> bytes:
    """The serialized fp16 copy of ``model_bytes`` (fp32 I/O kept)."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise MissingDependency(
            "onnx", "tools", "FP16 engines on TensorRT >= 10.12 (the ONNX is converted to fp16)"
        ) from None
    model = onnx.load_from_string(model_bytes)
    graph = model.graph
    inits = {i.name for i in graph.initializer}
    feeds = [i.name for i in graph.input if i.name not in inits]
    if not feeds or len(graph.output) != 1:
        raise EdgeqError(
            f"'{name}' has {len(feeds)} inputs and {len(graph.output)} outputs; edgeq graphs have 1 or "
            "more (a cells graph: crops and masks) and 1"
        )
    keep = {
        node.input[i]
        for node in graph.node
        for (op, i) in KEEP_FLOAT32
        if node.op_type == op and len(node.input) > i
    }
    for init in graph.initializer:
        if init.data_type == TensorProto.FLOAT and init.name not in keep:
            init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init).astype("float16"), init.name))
    for node in graph.node:
        if node.op_type == "Constant" and node.output[0] not in keep:
            for attr in node.attribute:
                if attr.name == "value" and attr.t.data_type == TensorProto.FLOAT:
                    attr.t.CopyFrom(
                        numpy_helper.from_array(numpy_helper.to_array(attr.t).astype("float16"), attr.t.name)
                    )
        if node.op_type == "Cast":
            for attr in node.attribute:
                if attr.name == "to" and attr.i == TensorProto.FLOAT:
                    attr.i = TensorProto.FLOAT16
    out = graph.output[0].name
    renamed: Dict[str, str] = {inp: inp + "_fp16" for inp in feeds}
    for node in graph.node:
        for i, x in enumerate(node.input):
            if x in renamed:
                node.input[i] = renamed[x]
        for i, y in enumerate(node.output):
            if y == out:
                node.output[i] = out + "_fp16"
    for i, inp in enumerate(feeds):
        cast = "edgeq_input_to_fp16" + (f"_{i}" if i else "")
        graph.node.insert(
            i, helper.make_node("Cast", [inp], [inp + "_fp16"], to=TensorProto.FLOAT16, name=cast)
        )
    graph.node.append(
        helper.make_node("Cast", [out + "_fp16"], [out], to=TensorProto.FLOAT, name="edgeq_output_to_fp32")
    )
    for vi in graph.value_info:
        if vi.type.tensor_type.elem_type == TensorProto.FLOAT and vi.name not in keep:
            vi.type.tensor_type.elem_type = TensorProto.FLOAT16
    return model.SerializeToString()
