"""The machine's own int8 limit: a QDQ int8 convolution micro-benchmark on OpenVINO's CPU plugin.

A step's achieved MAC/s means little alone; beside what the same library reaches on one large
int8 matrix product (the best case for its kernels: VNNI / AMX where present, both cores, no
pre/post-processing, no small layers) it says how much of the machine the step uses. The model
is built in memory (onnx helper): ``Y = conv(DQ(Q(X)), DQ(W_int8))``, one large layer; the figure
is the best of ``repeats`` calls, MACs = N * H * W * C_in * C_out * k * k.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional

import numpy as np

from ..errors import EdgeqError


@dataclass(frozen=True)
class ConvStack:
    """``layers`` int8 convolutions ``channels -> channels`` of ``kernel`` x ``kernel`` on a
    ``(batch, channels, size, size)`` input."""

    batch: int = 16
    channels: int = 256
    size: int = 40
    kernel: int = 3
    layers: int = 4

    @property
    def macs(self) -> int:
        return (
            self.layers * self.batch * self.size * self.size * self.channels * self.channels * self.kernel**2
        )


def conv_model(stack: ConvStack, activations: str = "uint8") -> bytes:
    """Serialized ONNX of the ``stack``'s QDQ int8 convolutions with ReLU between.

    Convolutions, as the networks are made of, and the op OpenVINO's low-precision passes lower
    to int8 kernels from QDQ; several in a row so the float input/output conversions at the ends
    (one layer alone spends most of its time there) do not hide the kernels' rate.
    """
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    act = TensorProto.UINT8 if activations == "uint8" else TensorProto.INT8
    inits = [
        numpy_helper.from_array(np.array(0.01, np.float32), "w_s"),
        numpy_helper.from_array(np.array(0, np.int8), "w_z"),
        numpy_helper.from_array(np.array(0.02, np.float32), "x_s"),
        helper.make_tensor("x_z", act, [], [0]),
    ]
    nodes = []
    x = "x"
    channels, kernel = stack.channels, stack.kernel
    for i in range(stack.layers):
        w = rng.integers(-3, 4, size=(channels, channels, kernel, kernel), dtype=np.int8)
        inits.append(numpy_helper.from_array(w, f"w{i}"))
        nodes += [
            helper.make_node("QuantizeLinear", [x, "x_s", "x_z"], [f"q{i}"]),
            helper.make_node("DequantizeLinear", [f"q{i}", "x_s", "x_z"], [f"d{i}"]),
            helper.make_node("DequantizeLinear", [f"w{i}", "w_s", "w_z"], [f"wd{i}"]),
            helper.make_node("Conv", [f"d{i}", f"wd{i}"], [f"c{i}"], pads=[kernel // 2] * 4),
            helper.make_node("Relu", [f"c{i}"], [f"r{i}"]),
        ]
        x = f"r{i}"
    shape = [stack.batch, channels, stack.size, stack.size]
    graph = helper.make_graph(
        nodes,
        "int8_convs",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info(x, TensorProto.FLOAT, shape)],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return model.SerializeToString()


def int8_peak(
    stack: ConvStack = ConvStack(),
    repeats: int = 10,
    threads: Optional[int] = None,
    activations: str = "uint8",
) -> Dict[str, Any]:
    """Best-of-``repeats`` int8 convolution on OpenVINO CPU: ``{gmacs_per_s, best_ms, median_ms, ...}``."""
    try:
        import openvino as ov
    except ImportError:
        raise EdgeqError("the int8 peak needs OpenVINO: pip install 'edgeq[openvino]'") from None
    from ..runtime.timing import available_cores

    threads = threads or available_cores()
    core = ov.Core()
    model = core.read_model(conv_model(stack, activations), b"")
    compiled = core.compile_model(
        model,
        "CPU",
        {
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_NUM_THREADS": threads,
            "INFERENCE_PRECISION_HINT": "f32",
            "NUM_STREAMS": 1,
        },
    )
    req = compiled.create_infer_request()
    x = (
        np.random.default_rng(1)
        .uniform(0, 4, size=(stack.batch, stack.channels, stack.size, stack.size))
        .astype(np.float32)
    )
    for _ in range(3):
        req.infer({0: x}, share_inputs=True)
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        req.infer({0: x}, share_inputs=True)
        ms.append((time.perf_counter() - t0) * 1e3)
    best = min(ms)
    return {
        "library": f"OpenVINO {ov.__version__} CPU",
        "shape": asdict(stack),
        "activations": activations,
        "threads": threads,
        "macs": stack.macs,
        "best_ms": best,
        "median_ms": float(np.median(ms)),
        "gmacs_per_s": stack.macs / (best / 1e3) / 1e9,
    }
