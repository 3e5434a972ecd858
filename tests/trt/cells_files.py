"""A small deployable refine set for the TensorRT cells tests, made here without torch.

``deploy(folder)`` writes what ``edgeq calibrate`` deploys, on a 4-conv chain with random weights
(32-pixel input, 8 x 8 cells, 4 rotations): the fp32 twin ``m.onnx`` (edgeq metadata, weight
digest), its cells graph ``m.cells.onnx`` (:func:`edgeq.quant.cells_graph.write_cells_model`,
block 2) and the QDQ INT8 file ``m.int8.onnx`` (ONNX Runtime's quantizer) whose refine entry
names both with their sha256 and a cells rule. Needs onnx and onnxruntime (the toolchain).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

import numpy as np

from edgeq.fileio import file_sha256
from edgeq.runtime.spec import ModelSpec

SPEC = ModelSpec(arch="chain-32", input_size=32, output_size=8, num_rotations=4, heightmap_size=(24, 24))
#: (c_in, c_out, kernel, stride, pad) of the chain
CONVS = ((4, 8, 3, 2, 1), (8, 8, 3, 2, 1), (8, 8, 3, 1, 1), (8, 2, 1, 1, 0))
BLOCK = 2


def chain_model(seed: int = 0):  # type: ignore[no-untyped-def]
    """The fp32 twin: convs with ReLU between, ``heightmaps`` (batch, 4, 32, 32) -> ``q``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from edgeq.runtime import digest
    from edgeq.runtime.onnx_meta import metadata_props

    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "heightmaps"
    for i, (ci, co, k, s, p) in enumerate(CONVS):
        w = (rng.standard_normal((co, ci, k, k)) * np.sqrt(2.0 / (ci * k * k))).astype(np.float32)
        b = (rng.standard_normal(co) * 0.1).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
        y = "q" if i == len(CONVS) - 1 else f"c{i}"
        nodes.append(
            helper.make_node(
                "Conv", [x, f"w{i}", f"b{i}"], [y], kernel_shape=[k, k], strides=[s, s], pads=[p] * 4
            )
        )
        if y != "q":
            nodes.append(helper.make_node("Relu", [y], [f"r{i}"]))
            y = f"r{i}"
        x = y
    r, o = SPEC.input_size, SPEC.output_size
    graph = helper.make_graph(
        nodes,
        "chain",
        [helper.make_tensor_value_info("heightmaps", TensorProto.FLOAT, ["batch", 4, r, r])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", 2, o, o])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="edgeq")
    model.ir_version = 8
    info = {"precision": "fp32", "input_name": "heightmaps", "output_name": "q"}
    for key, value in metadata_props(SPEC, info).items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    digest.seal(model)
    onnx.checker.check_model(model)
    return model


def _quantized(twin: Path, out: Path) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    rng = np.random.default_rng(7)
    r = SPEC.input_size
    batches = [rng.standard_normal((SPEC.num_rotations, 4, r, r)).astype(np.float32) for _ in range(3)]

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter([{"heightmaps": b} for b in batches])

        def get_next(self):  # type: ignore[no-untyped-def]
            return next(self.it, None)

    quantize_static(
        str(twin),
        str(out),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
    )


def deploy(folder: Path, bound: float = 0.2, cap: int = 4, windows_mean: float = 2.5) -> Dict[str, Path]:
    """Twin, cells graph and INT8 file side by side in ``folder`` (see the module docstring)."""
    import onnx

    from edgeq.quant.cells_graph import write_cells_model
    from edgeq.runtime import digest

    folder.mkdir(parents=True, exist_ok=True)
    twin, cells, int8 = folder / "m.onnx", folder / "m.cells.onnx", folder / "m.int8.onnx"
    onnx.save(chain_model(), str(twin))
    write_cells_model(twin, cells, SPEC.input_size, file_sha256(twin), block=BLOCK)
    _quantized(twin, int8)
    proto = onnx.load(str(int8))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["precision"] = "int8-qdq"
            info["refine"] = {
                "format": 2,
                "float_model": twin.name,
                "float_sha256": file_sha256(twin),
                "default": "cells",
                "default_k": 2,
                "bound": 1.0,
                "max_rotations": SPEC.num_rotations,
                "cells": {
                    "model": cells.name,
                    "sha256": file_sha256(cells),
                    "bound": float(bound),
                    "cap": int(cap),
                    "windows_mean": float(windows_mean),
                },
            }
            e.value = json.dumps(info)
    digest.seal(proto)
    onnx.save(proto, str(int8))
    return {"twin": twin, "cells": cells, "int8": int8}
