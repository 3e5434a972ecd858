"""Run a TensorRT engine built by ``edgeq build-engine``: the part of TensorRT that runs on the robot.

:class:`EngineRunner` checks the engine's sidecar against this machine (TensorRT version, device,
model spec, precision) before deserialising, then holds the context, stream and device buffers
for one ``(K, 4, R, R) -> (K, 2, o, o)`` call per decision. It uses the tensor API only
(``set_input_shape``, ``set_tensor_address``, ``execute_async_v3``: TensorRT 8.5 to 11), and the
call is four C calls from Python (copy in, execute, copy out, synchronise) with everything else
prepared once: it is on the 16 ms hot path. Engines are built beside it, on the target
(:mod:`edgeq.runtime.trt.build`). Torch-free, Python 3.8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional, Union

import numpy as np

from ...errors import EdgeqError
from ..onnx_meta import INPUT_NAME, OUTPUT_NAME
from ..spec import ModelSpec
from . import compat
from .engine_info import check_engine, read_engine_info


class EngineRunner:
    """One deserialised engine with its buffers: ``run(batch) -> (K, 2, o, o)`` float32."""

    def __init__(
        self,
        engine_path: Union[str, Path],
        spec: Optional[ModelSpec] = None,
        precision: Optional[str] = None,
        device_index: int = 0,
        cudart: Any = None,
    ) -> None:
        self.engine_path = Path(engine_path)
        self.info = read_engine_info(self.engine_path)
        self.trt = trt = compat.import_tensorrt("running TensorRT engines")
        self.dev = compat.CudaDevice(device_index, cudart)
        check_engine(
            self.engine_path,
            self.info,
            trt_version=str(trt.__version__),
            device_name=self.dev.name,
            compute_capability=self.dev.compute_capability,
            spec=spec,
            precision=precision,
        )
        s = self.info.model_spec
        self.in_shape = (s.num_rotations, 4, s.input_size, s.input_size)
        self.out_shape = (s.num_rotations, 2, s.output_size, s.output_size)
        self.d_in = self.d_out = self.stream = 0
        self.engine: Any = None
        try:
            with self.dev:
                self._load(trt)
        except BaseException:
            self.close()
            raise

    def _load(self, trt: Any) -> None:
        self.logger = trt.Logger(trt.Logger.WARNING)
        self.runtime = trt.Runtime(self.logger)
        if self.info.dla_core is not None:
            self.runtime.DLA_core = int(self.info.dla_core)
        self.engine = self.runtime.deserialize_cuda_engine(self.engine_path.read_bytes())
        if self.engine is None:
            raise EdgeqError(
                f"TensorRT could not deserialise '{self.engine_path.name}'; rebuild it with edgeq build-engine"
            )
        self.context = self.engine.create_execution_context()
        input_name, output_name = self.info.input_name or INPUT_NAME, self.info.output_name or OUTPUT_NAME
        self._check_tensors(trt, input_name, output_name)
        self.input_name = input_name
        self.dynamic = bool(self.info.batch_range) and -1 in tuple(self.engine.get_tensor_shape(input_name))
        if -1 in tuple(self.engine.get_tensor_shape(input_name)):
            self.context.set_input_shape(input_name, self.in_shape)
        self._batch = self.in_shape[0]
        out = tuple(self.context.get_tensor_shape(output_name))
        if out != self.out_shape:
            raise EdgeqError(f"engine output shape {out}; expected {self.out_shape} for its spec")
        self.in_bytes = int(np.prod(self.in_shape)) * 4
        self.out_bytes = int(np.prod(self.out_shape)) * 4
        self.d_in, self.d_out = self.dev.malloc(self.in_bytes), self.dev.malloc(self.out_bytes)
        self.stream = self.dev.stream()
        for name, ptr in ((input_name, self.d_in), (output_name, self.d_out)):
            if not self.context.set_tensor_address(name, ptr):
                raise EdgeqError(
                    f"TensorRT refused the buffer of tensor '{name}' in '{self.engine_path.name}'"
                )
        self.h_out = np.empty(self.out_shape, dtype=np.float32)
        cudart = self.dev.cudart
        self._memcpy, self._sync = cudart.cudaMemcpyAsync, cudart.cudaStreamSynchronize
        self._execute = self.context.execute_async_v3
        self._h_out_ptr = self.h_out.ctypes.data

    def _check_tensors(self, trt: Any, input_name: str, output_name: str) -> None:
        engine = self.engine
        names: List[str] = [engine.get_tensor_name(i) for i in range(engine.num_io_tensors)]
        if sorted(names) != sorted([input_name, output_name]):
            raise EdgeqError(
                f"engine I/O tensors {names}; its sidecar says '{input_name}' -> '{output_name}'"
            )
        for n in names:
            if engine.get_tensor_dtype(n) != trt.DataType.FLOAT:
                raise EdgeqError(
                    f"engine tensor '{n}' is {engine.get_tensor_dtype(n)}; edgeq engines have float32 I/O"
                )
        if engine.get_tensor_mode(input_name) != trt.TensorIOMode.INPUT:
            raise EdgeqError(f"engine tensor '{input_name}' is not an input")

    def run(self, batch: np.ndarray) -> np.ndarray:
        """One batched call: host -> device, execute on the stream, device -> host, synchronise.

        An engine built for the fixed decision batch takes that shape only; one built for a range
        (``batch_range``, a float twin) takes 1..K rotations, the context's input shape set when
        the batch changes. Any other shape is refused before the copy (which would otherwise read
        past the end of a smaller host buffer); buffers are sized for K."""
        n = int(batch.shape[0]) if batch.ndim == 4 else 0
        if tuple(batch.shape[1:]) != self.in_shape[1:] or not (
            n == self.in_shape[0] or (self.dynamic and 1 <= n <= self.in_shape[0])
        ):
            want = (
                f"(1..{self.in_shape[0]}, {', '.join(map(str, self.in_shape[1:]))})"
                if self.dynamic
                else str(self.in_shape)
            )
            raise EdgeqError(
                f"engine '{self.engine_path.name}' takes a {want} batch, got {tuple(batch.shape)}"
            )
        if batch.dtype != np.float32 or not batch.flags.c_contiguous:
            batch = np.ascontiguousarray(batch, dtype=np.float32)
        if n != self._batch:
            if not self.context.set_input_shape(self.input_name, (n,) + self.in_shape[1:]):
                raise EdgeqError(
                    f"TensorRT refused batch {n} for '{self.engine_path.name}' (its profile: {self.info.batch_range})"
                )
            self._batch = n
        in_bytes, out_bytes = self.in_bytes // self.in_shape[0] * n, self.out_bytes // self.out_shape[0] * n
        stream = self.stream
        if self._memcpy(self.d_in, batch.ctypes.data, in_bytes, compat.H2D, stream):
            raise EdgeqError(f"CUDA copy to the device failed for '{self.engine_path.name}'")
        if not self._execute(stream):
            raise EdgeqError(f"TensorRT failed to execute '{self.engine_path.name}'")
        if self._memcpy(self._h_out_ptr, self.d_out, out_bytes, compat.D2H, stream) or self._sync(stream):
            raise EdgeqError(f"CUDA copy from the device failed for '{self.engine_path.name}'")
        return self.h_out[:n].copy()

    def close(self) -> None:
        """Free buffers, stream, context and engine (safe to call twice)."""
        dev = getattr(self, "dev", None)
        if dev is None:
            return
        self.context = self.engine = self.runtime = None
        for ptr in (self.d_in, self.d_out):
            dev.free(ptr)
        dev.destroy_stream(self.stream)
        self.d_in = self.d_out = self.stream = 0
        self.dev = None  # type: ignore[assignment]
