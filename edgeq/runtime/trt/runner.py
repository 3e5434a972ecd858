"""Run a TensorRT engine built by ``edgeq build-engine``: the part of TensorRT that runs on the robot.

:class:`EngineRunner` checks the engine's sidecar against this machine (TensorRT version, device,
model spec, precision) before deserialising, then holds the context, stream and device buffers
for one ``(K, 4, R, R) -> (K, 2, o, o)`` call per decision. Engine building lives in the toolchain
(:mod:`edgeq.trt.build`). Torch-free, Python 3.8.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np

from ...errors import EdgeqError
from ..onnx_meta import INPUT_NAME, OUTPUT_NAME
from ..spec import ModelSpec
from . import compat
from .engine_info import check_engine, read_engine_info


class EngineRunner:
    """One deserialised engine with its buffers: ``run(batch) -> (K, 2, o, o)`` float32."""

    def __init__(self, engine_path: Union[str, Path], spec: Optional[ModelSpec] = None,
                 precision: Optional[str] = None, device_index: int = 0) -> None:
        self.engine_path = Path(engine_path)
        self.info = read_engine_info(self.engine_path)
        trt = compat.import_tensorrt("running TensorRT engines")
        self.trt = trt
        self.version = compat.tensorrt_version(trt)
        self.dev = compat.CudaDevice(device_index)
        cuda = self.dev.cuda
        try:
            check_engine(self.engine_path, self.info, trt_version=str(trt.__version__), device_name=self.dev.name,
                         compute_capability=self.dev.compute_capability, spec=spec, precision=precision)
        except EdgeqError:
            self.dev.close()
            raise
        s = self.info.model_spec
        self.in_shape = (s.num_rotations, 4, s.input_size, s.input_size)
        self.out_shape = (s.num_rotations, 2, s.output_size, s.output_size)
        with self.dev:
            self.logger = trt.Logger(trt.Logger.WARNING)
            self.runtime = trt.Runtime(self.logger)
            if self.info.dla_core is not None:
                self.runtime.DLA_core = int(self.info.dla_core)
            self.engine = self.runtime.deserialize_cuda_engine(self.engine_path.read_bytes())
            if self.engine is None:
                raise EdgeqError(f"TensorRT could not deserialise '{self.engine_path.name}'; rebuild it with edgeq build-engine")
            self.context = self.engine.create_execution_context()
            self.stream = cuda.Stream()
            self.d_in = cuda.mem_alloc(int(np.prod(self.in_shape)) * 4)
            self.d_out = cuda.mem_alloc(int(np.prod(self.out_shape)) * 4)
            self.h_out = cuda.pagelocked_empty(self.out_shape, np.float32)
            self._bindings = self._bind(self.info.input_name or INPUT_NAME, self.info.output_name or OUTPUT_NAME)

    def _bind(self, input_name: str, output_name: str) -> Optional[List[int]]:
        """Set the input shape and buffer addresses; bindings list (TensorRT < 10) or None."""
        trt, engine, ctx = self.trt, self.engine, self.context
        if compat.uses_tensor_api(self.version):
            names = [engine.get_tensor_name(i) for i in range(engine.num_io_tensors)]
            self._check_names(names, input_name, output_name)
            for n in names:
                if engine.get_tensor_dtype(n) != trt.float32:
                    raise EdgeqError(f"engine tensor '{n}' is {engine.get_tensor_dtype(n)}; edgeq engines have float32 I/O")
            if -1 in tuple(engine.get_tensor_shape(input_name)):
                ctx.set_input_shape(input_name, self.in_shape)
            self._check_out(tuple(ctx.get_tensor_shape(output_name)))
            ctx.set_tensor_address(input_name, int(self.d_in))
            ctx.set_tensor_address(output_name, int(self.d_out))
            return None
        names = [engine.get_binding_name(i) for i in range(engine.num_bindings)]
        self._check_names(names, input_name, output_name)
        i_in, i_out = engine.get_binding_index(input_name), engine.get_binding_index(output_name)
        for i in (i_in, i_out):
            if engine.get_binding_dtype(i) != trt.float32:
                raise EdgeqError(f"engine binding '{names[i]}' is {engine.get_binding_dtype(i)}; edgeq engines have float32 I/O")
        if -1 in tuple(engine.get_binding_shape(i_in)):
            ctx.set_binding_shape(i_in, self.in_shape)
        self._check_out(tuple(ctx.get_binding_shape(i_out)))
        bindings = [0] * engine.num_bindings
        bindings[i_in], bindings[i_out] = int(self.d_in), int(self.d_out)
        return bindings

    def _check_names(self, names: List[str], input_name: str, output_name: str) -> None:
        if sorted(names) != sorted([input_name, output_name]):
            raise EdgeqError(f"engine I/O tensors {names}; its sidecar says '{input_name}' -> '{output_name}'")

    def _check_out(self, shape: Tuple[int, ...]) -> None:
        if shape != self.out_shape:
            raise EdgeqError(f"engine output shape {shape}; expected {self.out_shape} for its spec")

    def run(self, batch: np.ndarray) -> np.ndarray:
        """One batched call: host -> device, execute on the stream, device -> host."""
        cuda = self.dev.cuda
        with self.dev:
            cuda.memcpy_htod(self.d_in, np.ascontiguousarray(batch, dtype=np.float32))
            if self._bindings is None:
                ok = self.context.execute_async_v3(stream_handle=self.stream.handle)
            else:
                ok = self.context.execute_async_v2(bindings=self._bindings, stream_handle=self.stream.handle)
            cuda.memcpy_dtoh_async(self.h_out, self.d_out, self.stream)
            self.stream.synchronize()
        if not ok:
            raise EdgeqError(f"TensorRT failed to execute '{self.engine_path.name}'")
        return np.array(self.h_out, copy=True)

    def close(self) -> None:
        """Free buffers, context and engine, then release the CUDA context."""
        if getattr(self, "engine", None) is None:
            return
        with self.dev:
            for buf in (self.d_in, self.d_out):
                with contextlib.suppress(self.dev.cuda.Error):  # e.g. LogicError on a dead context
                    buf.free()
            self.context = self.engine = self.runtime = None
            self.stream = None
        self.dev.close()
