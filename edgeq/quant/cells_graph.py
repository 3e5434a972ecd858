"""The cells graph of a float twin: the same folded weights, valid padding, masked conv inputs.

:mod:`edgeq.runtime.refine.cells` explains why a crop through such a graph gives the full pass's
Q values exactly. This module derives the receptive field from the twin's ONNX graph (a chain of
Conv nodes with point-wise nodes between them) and writes the graph that takes
``(n, C, crop, crop)`` crops plus a row and a column mask per padded conv and returns
``(n, 2, block, block)``. A graph with anything else between its convs (pooling, upsampling,
concatenation, skip connections: VPG's DenseNet) has no derivable cell field and is refused in
one line; whole-rotation re-scoring still works for it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import onnx
from onnx import TensorProto, helper, numpy_helper

from ..errors import EdgeqError
from ..runtime.refine.cells import CellGeometry, ConvGeometry

#: Nodes that act on each value alone (a masked zero stays where the conv expects it).
POINTWISE = {
    "Relu",
    "LeakyRelu",
    "Clip",
    "Sigmoid",
    "Tanh",
    "HardSigmoid",
    "HardSwish",
    "Elu",
    "Selu",
    "PRelu",
    "Identity",
    "BatchNormalization",
    "Add",
    "Mul",
    "Sub",
    "Div",
}

#: The block side the cells graph is made for: a heightmap pixel's bilinear support lies inside a
#: 3 x 3 block of rotated-frame cells; 4 x 4 lets nearby pixels share a crop (docs/design.md §6.5).
DEFAULT_BLOCK = 4


def _attr(node: onnx.NodeProto, name: str, default: Any = None) -> Any:
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def conv_chain(proto: onnx.ModelProto) -> Tuple[List[onnx.NodeProto], str]:
    """The graph's Conv nodes in order, checked to form a single chain from the input to the
    output with only point-wise nodes between them; and the reason when they do not (else "")."""
    g = proto.graph
    consts = {i.name for i in g.initializer}
    consts |= {o for n in g.node if n.op_type == "Constant" for o in n.output}
    if len(g.input) - sum(1 for i in g.input if i.name in consts) != 1 or len(g.output) != 1:
        return [], "the graph has more than one input or output"
    current = next(i.name for i in g.input if i.name not in consts)
    convs: List[onnx.NodeProto] = []
    for node in g.node:
        if node.op_type == "Constant":
            continue
        dyn = [i for i in node.input if i and i not in consts]
        if dyn != [current]:
            return [], f"node {node.name or node.op_type} ({node.op_type}) is not on one chain of convs"
        if node.op_type == "Conv":
            convs.append(node)
        elif node.op_type not in POINTWISE:
            return (
                [],
                f"it holds a {node.op_type} node ({node.name or '?'}), whose receptive field edgeq "
                "does not derive",
            )
        if len(node.output) != 1:
            return [], f"node {node.name or node.op_type} has {len(node.output)} outputs"
        current = node.output[0]
    if current != g.output[0].name:
        return [], "the chain of convs does not end at the graph's output"
    if not convs:
        return [], "it has no conv"
    return convs, ""


def geometry(proto: onnx.ModelProto, input_size: int, block: int = DEFAULT_BLOCK) -> CellGeometry:
    """The receptive-field geometry of a conv-chain graph for ``input_size`` inputs."""
    convs, why = conv_chain(proto)
    if why:
        raise EdgeqError(
            f"cell re-scoring needs a network whose receptive field can be derived; {why}. "
            "Use whole-rotation re-scoring (refine=K or adaptive)",
            params=("refine",),
        )
    weights = {i.name: i for i in proto.graph.initializer}
    layers = []
    size = int(input_size)
    for node in convs:
        w = weights.get(node.input[1])
        if w is None:
            raise EdgeqError(f"conv {node.name} has no constant weights")
        c_out, c_in_g, kh, kw = (int(d) for d in w.dims)
        pads = list(_attr(node, "pads", [0, 0, 0, 0]))
        strides = list(_attr(node, "strides", [1, 1]))
        dil = list(_attr(node, "dilations", [1, 1]))
        groups = int(_attr(node, "group", 1))
        auto = _attr(node, "auto_pad", b"NOTSET")
        auto = auto.decode() if isinstance(auto, bytes) else str(auto)
        if (
            auto != "NOTSET"
            or kh != kw
            or len(set(pads)) != 1
            or len(set(strides)) != 1
            or len(set(dil)) != 1
        ):
            raise EdgeqError(
                f"conv {node.name}: cell re-scoring needs square kernels with the same padding, stride "
                f"and dilation on every side (kernel {kh}x{kw}, pads {pads}, strides {strides})"
            )
        layer = ConvGeometry(
            kernel=kh,
            stride=strides[0],
            pad=pads[0],
            dilation=dil[0],
            in_size=size,
            c_in=c_in_g * groups,
            c_out=c_out,
            groups=groups,
        )
        layers.append(layer)
        size = layer.out_size
    return CellGeometry(tuple(layers), min(block, size))


def cells_graph(proto: onnx.ModelProto, geo: CellGeometry) -> onnx.ModelProto:
    """The cells graph: every conv's pads set to 0, every padded conv's input multiplied by its
    row and column masks, crops in, ``(n, 2, block, block)`` out; weights and other nodes as they are."""
    convs, _ = conv_chain(proto)
    g = proto.graph
    src_in = next(i for i in g.input if i.name not in {t.name for t in g.initializer})
    channels = geo.layers[0].c_in
    sides = geo.sides(geo.block)
    inputs = [helper.make_tensor_value_info("crops", TensorProto.FLOAT, ["n", channels, geo.crop, geo.crop])]
    nodes: List[onnx.NodeProto] = []
    conv_index = {id(n): i for i, n in enumerate(convs)}
    rename = {src_in.name: "crops"}
    for node in g.node:
        new = onnx.NodeProto()
        new.CopyFrom(node)
        for j, name in enumerate(new.input):
            if name in rename:
                new.input[j] = rename[name]
        if node.op_type == "Conv":
            li = conv_index[id(node)]
            if geo.layers[li].masked:
                s = sides[li]
                r, c = f"mask{li}_rows", f"mask{li}_cols"
                inputs += [
                    helper.make_tensor_value_info(r, TensorProto.FLOAT, ["n", 1, s, 1]),
                    helper.make_tensor_value_info(c, TensorProto.FLOAT, ["n", 1, 1, s]),
                ]
                x = new.input[0]
                nodes.append(helper.make_node("Mul", [x, r], [f"{x}__mr{li}"], name=f"mask{li}_r"))
                nodes.append(
                    helper.make_node("Mul", [f"{x}__mr{li}", c], [f"{x}__m{li}"], name=f"mask{li}_c")
                )
                new.input[0] = f"{x}__m{li}"
            for a in new.attribute:
                if a.name == "pads":
                    del a.ints[:]
                    a.ints.extend([0, 0, 0, 0])
        nodes.append(new)
    out_name = g.output[0].name
    c_out = geo.layers[-1].c_out
    outputs = [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["n", c_out, geo.block, geo.block])]
    graph = helper.make_graph(nodes, "edgeq_cells", inputs, outputs, initializer=list(g.initializer))
    model = helper.make_model(graph, opset_imports=list(proto.opset_import), producer_name="edgeq")
    model.ir_version = proto.ir_version
    return model


def make_cells_model(
    twin: onnx.ModelProto,
    input_size: int,
    twin_sha256: str,
    block: int = DEFAULT_BLOCK,
    metadata: Optional[Dict[str, str]] = None,
) -> Tuple[onnx.ModelProto, CellGeometry]:
    """The cells graph of ``twin`` with its ``edgeq.cells`` geometry and the twin's spec in the metadata."""
    geo = geometry(twin, input_size, block)
    model = cells_graph(twin, geo)
    props = {p.key: p.value for p in twin.metadata_props}
    if metadata:
        props.update(metadata)
    info = {
        "precision": "fp32",
        "kind": "cells",
        "twin_sha256": twin_sha256,
        "input_name": "crops",
        "output_name": twin.graph.output[0].name,
    }
    props["edgeq.info"] = json.dumps(info, sort_keys=True)
    props["edgeq.cells"] = json.dumps(geo.to_dict(), sort_keys=True)
    props.pop("edgeq.graph_sha256", None)
    for k, v in props.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    return model, geo


def write_cells_model(
    twin_path: Path, output: Path, input_size: int, twin_sha256: str, block: int = DEFAULT_BLOCK
) -> CellGeometry:
    """Write the cells graph of the twin at ``twin_path`` to ``output`` (atomically)."""
    from ..fileio import atomic_write_bytes

    twin = onnx.load(str(twin_path))
    model, geo = make_cells_model(twin, input_size, twin_sha256, block)
    atomic_write_bytes(Path(output), model.SerializeToString())
    return geo


def weight_arrays(proto: onnx.ModelProto) -> Dict[str, Any]:
    """Initializers as numpy arrays (tests and the torch reference)."""
    return {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
