"""Run a TensorRT engine built by ``edgeq build-engine``: the part of TensorRT that runs on the robot.

:class:`EngineRunner` checks the engine's sidecar against this machine (TensorRT version, device,
model spec, precision) before deserialising, then holds the context, stream and device buffers
for one ``(K, 4, R, R) -> (K, 2, o, o)`` call per decision. It uses the tensor API only
(``set_input_shape``, ``set_tensor_address``, ``execute_async_v3``: TensorRT 8.5 to 11), and the
call is four C calls from Python (copy in, execute, copy out, synchronise) with everything else
prepared once: it is on the 16 ms hot path. :class:`CellsEngineRunner` runs an engine of several
named inputs that share one dynamic batch axis (the cells graph of ``edgeq build-engine
--refine``: crops and masks, one optimisation profile 1..max blocks), each input with its own
device buffer sized for the profile's max; both share the loading, binding and the copy /
execute / copy / synchronise call (:class:`_Engine`). Engines are built beside it, on the target
(:mod:`edgeq.runtime.trt.build`). Torch-free, Python 3.8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ...errors import EdgeqError
from ..onnx_meta import INPUT_NAME, OUTPUT_NAME
from ..spec import ModelSpec
from . import compat
from .engine_info import check_engine, read_engine_info, rebuild_command

Shape = Tuple[int, ...]


class _Engine:
    """What every runner shares: the checked sidecar, the deserialised engine and its context,
    device buffers bound to tensors by name, one stream, and the one call per run."""

    engine_path: Path
    engine: Any = None
    stream: int = 0

    def _open(
        self,
        engine_path: Union[str, Path],
        spec: Optional[ModelSpec],
        precision: Optional[str],
        device_index: int,
        cudart: Any,
    ) -> None:
        """Read and check the sidecar against this TensorRT and device (before deserialising)."""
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
        self._buffers: List[int] = []
        self.stream = 0
        self.engine = None

    def _start(self) -> None:
        """Deserialise, then the runner's own :meth:`_load`; everything freed again on failure."""
        try:
            with self.dev:
                self._deserialise(self.trt)
                self._load(self.trt)
        except BaseException:
            self.close()
            raise

    def _load(self, trt: Any) -> None:  # pragma: no cover - every runner has its own
        raise NotImplementedError

    def _deserialise(self, trt: Any) -> None:
        self.logger = trt.Logger(trt.Logger.WARNING)
        self.runtime = trt.Runtime(self.logger)
        if self.info.dla_core is not None:
            self.runtime.DLA_core = int(self.info.dla_core)
        self.engine = self.runtime.deserialize_cuda_engine(self.engine_path.read_bytes())
        if self.engine is None:
            raise EdgeqError(
                f"TensorRT could not deserialise '{self.engine_path.name}'; "
                f"rebuild it with '{rebuild_command(self.engine_path, self.info)}'"
            )
        self.context = self.engine.create_execution_context()

    def _check_tensors(self, trt: Any, inputs: Sequence[str], outputs: Sequence[str]) -> None:
        """The engine's I/O tensors are exactly the sidecar's, float32, inputs as inputs."""
        engine = self.engine
        names: List[str] = [engine.get_tensor_name(i) for i in range(engine.num_io_tensors)]
        if sorted(names) != sorted(list(inputs) + list(outputs)):
            raise EdgeqError(
                f"engine I/O tensors {names}; its sidecar says "
                f"{', '.join(repr(n) for n in inputs)} -> {', '.join(repr(n) for n in outputs)}"
            )
        for n in names:
            if engine.get_tensor_dtype(n) != trt.DataType.FLOAT:
                raise EdgeqError(
                    f"engine tensor '{n}' is {engine.get_tensor_dtype(n)}; edgeq engines have float32 I/O"
                )
        for n in inputs:
            if engine.get_tensor_mode(n) != trt.TensorIOMode.INPUT:
                raise EdgeqError(f"engine tensor '{n}' is not an input")

    def _set_shape(self, name: str, shape: Shape) -> None:
        if not self.context.set_input_shape(name, shape):
            raise EdgeqError(
                f"TensorRT refused shape {shape} for input '{name}' of '{self.engine_path.name}' "
                f"(its profile: {self._profile_text()})"
            )

    def _profile_text(self) -> str:
        return str(self.info.batch_range or "fixed batch")

    def _bind(self, name: str, nbytes: int) -> int:
        """A device buffer of ``nbytes`` for tensor ``name``, its address given to the context."""
        ptr = self.dev.malloc(nbytes)
        self._buffers.append(ptr)
        if not self.context.set_tensor_address(name, ptr):
            raise EdgeqError(f"TensorRT refused the buffer of tensor '{name}' in '{self.engine_path.name}'")
        return ptr

    def _prepare_call(self, output_name: str, out_shape: Shape) -> None:
        """The output's device and host buffers, the stream, and the C calls of :meth:`_call`."""
        self._d_out = self._bind(output_name, int(np.prod(out_shape)) * 4)
        self.h_out = np.empty(out_shape, dtype=np.float32)
        self._h_out_ptr = self.h_out.ctypes.data
        self.stream = self.dev.stream()
        cudart = self.dev.cudart
        self._memcpy, self._sync = cudart.cudaMemcpyAsync, cudart.cudaStreamSynchronize
        self._execute = self.context.execute_async_v3

    def _call(self, copies: Sequence[Tuple[int, int, int]], out_bytes: int) -> None:
        """Host -> device for each ``(device ptr, host ptr, bytes)``, execute on the stream,
        ``out_bytes`` of the output device -> host, synchronise."""
        stream, memcpy = self.stream, self._memcpy
        for dst, src, nbytes in copies:
            if memcpy(dst, src, nbytes, compat.H2D, stream):
                raise EdgeqError(f"CUDA copy to the device failed for '{self.engine_path.name}'")
        if not self._execute(stream):
            raise EdgeqError(f"TensorRT failed to execute '{self.engine_path.name}'")
        if memcpy(self._h_out_ptr, self._d_out, out_bytes, compat.D2H, stream) or self._sync(stream):
            raise EdgeqError(f"CUDA copy from the device failed for '{self.engine_path.name}'")

    def close(self) -> None:
        """Free buffers, stream, context and engine (safe to call twice)."""
        dev = getattr(self, "dev", None)
        if dev is None:
            return
        self.context = self.engine = self.runtime = None
        for ptr in getattr(self, "_buffers", []):
            dev.free(ptr)
        self._buffers = []
        dev.destroy_stream(self.stream)
        self.stream = 0
        self.dev = None  # type: ignore[assignment]


class EngineRunner(_Engine):
    """One deserialised engine with its buffers: ``run(batch) -> (K, 2, o, o)`` float32."""

    def __init__(
        self,
        engine_path: Union[str, Path],
        spec: Optional[ModelSpec] = None,
        precision: Optional[str] = None,
        device_index: int = 0,
        cudart: Any = None,
    ) -> None:
        self._open(engine_path, spec, precision, device_index, cudart)
        s = self.info.model_spec
        self.in_shape = (s.num_rotations, 4, s.input_size, s.input_size)
        self.out_shape = (s.num_rotations, 2, s.output_size, s.output_size)
        self.d_in = 0
        self._start()

    def _load(self, trt: Any) -> None:
        input_name, output_name = self.info.input_name or INPUT_NAME, self.info.output_name or OUTPUT_NAME
        self._check_tensors(trt, [input_name], [output_name])
        self.input_name, self.output_name = input_name, output_name
        self.dynamic = bool(self.info.batch_range) and -1 in tuple(self.engine.get_tensor_shape(input_name))
        if -1 in tuple(self.engine.get_tensor_shape(input_name)):
            self.context.set_input_shape(input_name, self.in_shape)
        self._batch = self.in_shape[0]
        out = tuple(self.context.get_tensor_shape(output_name))
        if out != self.out_shape:
            raise EdgeqError(f"engine output shape {out}; expected {self.out_shape} for its spec")
        self.in_bytes = int(np.prod(self.in_shape)) * 4
        self.out_bytes = int(np.prod(self.out_shape)) * 4
        self.d_in = self._bind(input_name, self.in_bytes)
        self._prepare_call(output_name, self.out_shape)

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
            self._set_shape(self.input_name, (n,) + self.in_shape[1:])
            self._batch = n
        in_bytes = self.in_bytes // self.in_shape[0] * n
        self._call(((self.d_in, batch.ctypes.data, in_bytes),), self.out_bytes // self.out_shape[0] * n)
        return self.h_out[:n].copy()

    def close(self) -> None:
        super().close()
        self.d_in = 0


class CellsEngineRunner(_Engine):
    """An engine of several named inputs sharing one dynamic batch axis, with the one
    optimisation profile its sidecar records: ``run(feeds) -> (n, ...)`` float32.

    Built by ``edgeq build-engine X.int8.onnx --precision int8 --refine K`` from the cells graph
    (crops plus a row and a column mask per padded conv, batch = the crop blocks of a step; fp32,
    TF32 off); the ``trt-fp32`` backend runs it like any engine. At load the engine's
    inputs, their dynamic batch axis and their profile (``get_tensor_profile_shape``) are checked
    against the sidecar, and every input gets a device buffer for the profile's max batch. A run
    sets every input's shape when the batch changes (``set_input_shape`` per input: TensorRT
    needs all of them before ``execute_async_v3``), copies each input, executes and copies the
    output back; a batch outside the profile is refused in one line before any copy.
    """

    def __init__(
        self,
        engine_path: Union[str, Path],
        spec: Optional[ModelSpec] = None,
        precision: Optional[str] = "fp32",
        device_index: int = 0,
        cudart: Any = None,
    ) -> None:
        self._open(engine_path, spec, precision, device_index, cudart)
        info, name = self.info, self.engine_path.name
        if not info.profile or not info.output_shape:
            raise EdgeqError(
                f"engine '{name}' records no input profile in its sidecar, so it is no cells engine; "
                f"build that with '{rebuild_command(self.engine_path, info)}'"
            )
        self.profile: List[Tuple[str, Shape, Shape, Shape]] = [
            (str(p["name"]), tuple(p["min"]), tuple(p["opt"]), tuple(p["max"])) for p in info.profile
        ]
        self.input_names = [p[0] for p in self.profile]
        lows = {p[1][0] for p in self.profile}
        highs = {p[3][0] for p in self.profile}
        if len(lows) != 1 or len(highs) != 1 or any(p[1][1:] != p[3][1:] for p in self.profile):
            raise EdgeqError(
                f"engine '{name}': its sidecar's profile varies more than one shared batch axis "
                f"({self._profile_text()})"
            )
        self.min_batch, self.max_batch = lows.pop(), highs.pop()
        self.tails: Dict[str, Shape] = {p[0]: p[3][1:] for p in self.profile}
        self.output_name = info.output_name
        self.out_shape: Shape = tuple(info.output_shape)
        if self.out_shape[0] != self.max_batch:
            raise EdgeqError(
                f"engine '{name}': its sidecar's output shape {self.out_shape} is not at the profile's "
                f"max batch {self.max_batch}"
            )
        self._ptrs: Dict[str, int] = {}
        self._start()

    def _profile_text(self) -> str:
        return "; ".join(f"{n} min {lo} opt {opt} max {hi}" for n, lo, opt, hi in self.profile)

    def _load(self, trt: Any) -> None:
        self._check_tensors(trt, self.input_names, [self.output_name])
        engine = self.engine
        for n, lo, opt, hi in self.profile:
            have = tuple(engine.get_tensor_shape(n))
            if len(have) != len(hi) or have[0] != -1 or have[1:] != hi[1:]:
                raise EdgeqError(
                    f"engine input '{n}' has shape {have}; its sidecar's profile needs (-1, "
                    f"{', '.join(map(str, hi[1:]))})"
                )
            got = tuple(tuple(int(v) for v in s) for s in engine.get_tensor_profile_shape(n, 0))
            if got != (lo, opt, hi):
                raise EdgeqError(
                    f"engine input '{n}' has the profile min/opt/max {got}; its sidecar says {(lo, opt, hi)}"
                )
            self._set_shape(n, hi)
        self._batch = self.max_batch
        out = tuple(self.context.get_tensor_shape(self.output_name))
        if out != self.out_shape:
            raise EdgeqError(
                f"engine output shape {out} at batch {self.max_batch}; its sidecar says {self.out_shape}"
            )
        for n, _, _, hi in self.profile:
            self._ptrs[n] = self._bind(n, int(np.prod(hi)) * 4)
        self._out_row = int(np.prod(self.out_shape[1:])) * 4
        self._prepare_call(self.output_name, self.out_shape)

    def run(self, feeds: Mapping[str, np.ndarray]) -> np.ndarray:
        """One call on ``feeds`` (input name -> ``(n, ...)`` array, the same n for all)."""
        if sorted(feeds) != sorted(self.input_names):
            raise EdgeqError(
                f"engine '{self.engine_path.name}' takes inputs {self.input_names}, got {sorted(feeds)}"
            )
        first = feeds[self.input_names[0]]
        n = int(first.shape[0]) if first.ndim else 0
        arrays = []
        for name in self.input_names:
            a = feeds[name]
            if not self.min_batch <= n <= self.max_batch or tuple(a.shape) != (n,) + self.tails[name]:
                raise EdgeqError(
                    f"engine '{self.engine_path.name}' takes ({self.min_batch}..{self.max_batch}, "
                    f"{', '.join(map(str, self.tails[name]))}) for '{name}', got {tuple(a.shape)} "
                    f"(its profile: batch {self.min_batch}..{self.max_batch}, "
                    f"opt {self.profile[0][2][0]})"
                )
            if a.dtype != np.float32 or not a.flags.c_contiguous:
                a = np.ascontiguousarray(a, dtype=np.float32)
            arrays.append(a)
        if n != self._batch:
            for name in self.input_names:
                self._set_shape(name, (n,) + self.tails[name])
            self._batch = n
        ptrs = self._ptrs
        self._call(
            [(ptrs[name], a.ctypes.data, a.nbytes) for name, a in zip(self.input_names, arrays)],
            self._out_row * n,
        )
        return self.h_out[:n].copy()
