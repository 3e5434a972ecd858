"""TensorRT / CUDA imports and version differences, in one place. Torch-free, Python 3.8.

edgeq supports TensorRT 8.5 (JetPack 5.1.x on Xavier NX, the newest it gets) to 10.x. What
differs between them, and which path edgeq takes:

- network creation: 8.x needs ``1 << NetworkDefinitionCreationFlag.EXPLICIT_BATCH``; in 10.x
  explicit batch is the only mode and the flag is deprecated (edgeq passes 0);
- workspace: ``config.set_memory_pool_limit(MemoryPoolType.WORKSPACE, n)`` (8.4+) else the old
  ``config.max_workspace_size``;
- I/O at run time: 8.x uses bindings (``num_bindings``, ``get_binding_index``,
  ``execute_async_v2``); 10.x removed them for the tensor API (``num_io_tensors``,
  ``get_tensor_name``, ``set_tensor_address``, ``execute_async_v3``). edgeq uses bindings before
  10 (the path JetPack 5's TensorRT 8.5 was tested with) and the tensor API from 10;
- implicit INT8 calibrators are deprecated from 10.1: edgeq still builds with them and warns.

Device memory goes through **pycuda** (``pip install pycuda``, which compiles against the CUDA
of the machine, JetPack's included): one documented path. The primary CUDA context is retained
and pushed around each call, which is the context TensorRT's runtime API uses as well.

Every import here is lazy: the module imports on any machine, and the functions raise
:class:`~edgeq.errors.MissingDependency` with the install command when a library is absent.
"""

from __future__ import annotations

import re
import warnings
from typing import Any, Tuple

from ...errors import EdgeqError, MissingDependency

MIN_VERSION = (8, 5)
#: First TensorRT release whose implicit-INT8 calibrator API is deprecated.
CALIBRATOR_DEPRECATED = (10, 1)
#: First TensorRT release without the bindings API.
TENSOR_API_FROM = (10, 0)


def parse_version(text: str) -> Tuple[int, ...]:
    """``"8.5.2.2"`` -> ``(8, 5, 2, 2)``; leading numeric parts only (``"10.0.0b6"`` -> (10, 0, 0))."""
    parts = []
    for piece in str(text).split("."):
        m = re.match(r"\d+", piece)
        if not m:
            break
        parts.append(int(m.group(0)))
        if m.group(0) != piece:
            break
    if not parts:
        raise EdgeqError(f"cannot read TensorRT version '{text}'; expected digits like 8.5.2")
    return tuple(parts)


def check_supported(version: Tuple[int, ...]) -> None:
    """Refuse TensorRT older than 8.5 with a one-line error."""
    if tuple(version[:2]) < MIN_VERSION:
        have = ".".join(str(v) for v in version)
        raise EdgeqError(f"TensorRT {have} is too old; edgeq needs TensorRT >= 8.5 (JetPack >= 5.1)")


def uses_tensor_api(version: Tuple[int, ...]) -> bool:
    """True when the run-time I/O goes through the tensor API (TensorRT >= 10)."""
    return tuple(version[:2]) >= TENSOR_API_FROM


def network_flags(trt: Any, version: Tuple[int, ...]) -> int:
    """``create_network`` flags: explicit batch before 10, default (0) from 10."""
    if uses_tensor_api(version):
        return 0
    return 1 << int(trt.NetworkDefinitionCreationFlag.EXPLICIT_BATCH)


def set_workspace(trt: Any, config: Any, nbytes: int) -> None:
    """Workspace limit with whichever API this TensorRT has."""
    if hasattr(config, "set_memory_pool_limit"):
        config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, int(nbytes))
    else:  # before 8.4 (kept for clarity; check_supported refuses those)
        config.max_workspace_size = int(nbytes)


def warn_if_calibrator_deprecated(version: Tuple[int, ...]) -> bool:
    """Warn that implicit INT8 is deprecated on TensorRT >= 10.1; returns whether it warned."""
    if tuple(version[:2]) >= CALIBRATOR_DEPRECATED:
        warnings.warn(
            "implicit INT8 (calibrator) is deprecated from TensorRT 10.1; prefer explicit INT8 from a "
            "QDQ model (edgeq calibrate / edgeq qat, then --int8-mode explicit)",
            DeprecationWarning,
            stacklevel=3,
        )
        return True
    return False


def import_tensorrt(purpose: str = "TensorRT engines") -> Any:
    """The ``tensorrt`` module, or MissingDependency naming the install command."""
    try:
        import tensorrt as trt
    except ImportError:
        raise MissingDependency("tensorrt", "tensorrt", purpose) from None
    check_supported(parse_version(trt.__version__))
    return trt


def tensorrt_version(trt: Any) -> Tuple[int, ...]:
    return parse_version(trt.__version__)


def import_pycuda(purpose: str = "TensorRT device memory") -> Any:
    """``pycuda.driver``, initialised; MissingDependency when pycuda is absent."""
    try:
        import pycuda.driver as cuda
    except ImportError:
        raise MissingDependency("pycuda", "tensorrt", purpose) from None
    cuda.init()
    if cuda.Device.count() < 1:
        raise EdgeqError("no CUDA device found; TensorRT backends need an NVIDIA GPU or a Jetson")
    return cuda


class CudaDevice:
    """The primary context of one CUDA device, pushed around each use (pycuda).

    ``with dev:`` makes it current for the calling thread; TensorRT's runtime API uses the same
    primary context, so buffers allocated here are valid for the engine.
    """

    def __init__(self, index: int = 0) -> None:
        self.cuda = import_pycuda()
        if not 0 <= index < self.cuda.Device.count():
            raise EdgeqError(f"CUDA device {index} does not exist; this machine has {self.cuda.Device.count()}")
        self.device = self.cuda.Device(index)
        self.context = self.device.retain_primary_context()

    @property
    def name(self) -> str:
        return str(self.device.name())

    @property
    def compute_capability(self) -> str:
        major, minor = self.device.compute_capability()
        return f"{major}.{minor}"

    def __enter__(self) -> CudaDevice:
        self.context.push()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.cuda.Context.pop()

    def close(self) -> None:
        """Release the retained primary context (after every buffer of it is freed)."""
        ctx, self.context = self.context, None
        if ctx is not None:
            ctx.detach()


def device_facts(index: int = 0) -> Tuple[str, str]:
    """(device name, compute capability "X.Y") of CUDA device ``index``."""
    dev = CudaDevice(index)
    try:
        return dev.name, dev.compute_capability
    finally:
        dev.close()
