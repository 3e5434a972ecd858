"""TensorRT / CUDA imports and version differences, in one place. Torch-free, Python 3.8.

edgeq supports TensorRT 8.5 (JetPack 5.1.x on Xavier NX, the newest it gets) to 11.x. What
differs between them, and which path edgeq takes (the surfaces in ``tests/trt/surfaces`` are the
record of each version's Python API):

- run time: the tensor API (``num_io_tensors``, ``get_tensor_name``, ``set_input_shape``,
  ``set_tensor_address``, ``execute_async_v3``), present from 8.5 on, is the only path; the binding
  API (deprecated in 8.5, gone in 10.0) is never used;
- build precision: before 10.12, weakly typed networks with ``BuilderFlag.FP16`` / ``INT8``;
  from 10.12 (flags deprecated) and on 11 (flags, calibrators and ``EXPLICIT_BATCH`` removed)
  strongly typed networks, precision from the ONNX: explicit INT8 from the QDQ file, FP16 from
  an fp16 copy of the ONNX made at build time;
- implicit INT8 (entropy-v2 calibrator + cache): normal on 8.5-10.0, deprecated from 10.1 (a
  visible notice), refused on 11 with one line naming the explicit alternative.

Device memory and streams go through the CUDA runtime library (``libcudart``, found by
``polygraphy.cuda``, NVIDIA's pure-Python wrapper) with ctypes: nothing compiles on the Jetson.
Every import here is lazy: the module imports on any machine, and the functions raise
:class:`~edgeq.errors.MissingDependency` / :class:`~edgeq.errors.EdgeqError` in one line.
"""

from __future__ import annotations

import ctypes
import re
import sys
from typing import Any, Optional, Tuple

from ...errors import EdgeqError, MissingDependency, first_line

MIN_VERSION = (8, 5)
#: First TensorRT major edgeq does not know (its API is unrecorded).
FIRST_UNKNOWN_MAJOR = 12
#: First release whose implicit-INT8 calibrator API is deprecated.
CALIBRATOR_DEPRECATED = (10, 1)
#: First release whose precision flags are deprecated: edgeq builds strongly typed from here.
STRONGLY_TYPED_FROM = (10, 12)
#: First release without weak typing (no precision flags, no calibrators).
WEAK_TYPING_REMOVED = (11, 0)
SUPPORTED = "8.5 to 11.x"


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


def version_text(version: Tuple[int, ...]) -> str:
    return ".".join(str(v) for v in version)


def check_supported(version: Tuple[int, ...]) -> None:
    """Refuse TensorRT older than 8.5 or newer than the last recorded major, in one line."""
    if tuple(version[:2]) < MIN_VERSION:
        raise EdgeqError(
            f"TensorRT {version_text(version)} is too old; edgeq supports TensorRT {SUPPORTED} "
            "(JetPack >= 5.1)"
        )
    if version[0] >= FIRST_UNKNOWN_MAJOR:
        raise EdgeqError(
            f"TensorRT {version_text(version)} is newer than edgeq knows; edgeq supports TensorRT {SUPPORTED}"
        )


def strongly_typed(version: Tuple[int, ...]) -> bool:
    """True where edgeq builds strongly typed networks (precision from the ONNX types)."""
    return tuple(version[:2]) >= STRONGLY_TYPED_FROM


def implicit_int8_available(version: Tuple[int, ...]) -> bool:
    """True where calibrators exist (before 11.0)."""
    return tuple(version[:2]) < WEAK_TYPING_REMOVED


def refuse_implicit_int8(version: Tuple[int, ...]) -> None:
    """One-line refusal of implicit INT8 on a TensorRT without calibrators."""
    if not implicit_int8_available(version):
        raise EdgeqError(
            f"implicit INT8 (calibration) does not exist in TensorRT {version_text(version)} "
            "(removed in 11.0); "
            "use explicit INT8: make a QDQ model with 'edgeq calibrate MODEL.onnx' or 'edgeq qat', then "
            "'edgeq build-engine MODEL.int8.onnx --precision int8'"
        )


def implicit_int8_notice(version: Tuple[int, ...]) -> Optional[str]:
    """The deprecation notice for implicit INT8 on this version, or None."""
    if tuple(version[:2]) >= CALIBRATOR_DEPRECATED:
        return (
            f"implicit INT8 (calibrator) is deprecated from TensorRT 10.1 "
            f"(this is {version_text(version)}) and "
            "removed in 11.0; prefer explicit INT8 from a QDQ model (edgeq calibrate / edgeq qat)"
        )
    return None


def notice(message: str) -> None:
    """Print a notice the user sees (stderr), unlike a DeprecationWarning Python hides."""
    print(f"edgeq: note: {message}", file=sys.stderr)


def import_tensorrt(purpose: str = "TensorRT engines") -> Any:
    """The supported ``tensorrt`` module; MissingDependency / one-line EdgeqError otherwise."""
    try:
        import tensorrt as trt
    except ImportError as e:
        if getattr(e, "name", None) in (None, "tensorrt"):
            raise MissingDependency("tensorrt", "tensorrt", purpose) from None
        raise EdgeqError(
            f"TensorRT is installed but does not import ({first_line(e)}); needed for {purpose}"
        ) from None
    except Exception as e:  # noqa: BLE001 - a broken install (OSError from libnvinfer, AttributeError) is one line
        raise EdgeqError(
            f"TensorRT is installed but does not import ({type(e).__name__}: {first_line(e)})"
        ) from None
    check_supported(parse_version(getattr(trt, "__version__", "0")))
    return trt


def tensorrt_version(trt: Any) -> Tuple[int, ...]:
    return parse_version(trt.__version__)


# ---- CUDA runtime (libcudart through ctypes) -------------------------------------------------------

H2D, D2H = 1, 2  # cudaMemcpyKind
_ATTR_CC_MAJOR, _ATTR_CC_MINOR = 75, 76  # cudaDevAttrComputeCapabilityMajor / Minor
_PROPS_BYTES = 8192  # larger than any cudaDeviceProp; its first field is char name[256]


def load_cudart(purpose: str = "TensorRT device memory") -> Any:
    """The CUDA runtime library (ctypes CDLL), located by ``polygraphy.cuda``."""
    try:
        from polygraphy import cuda as pg_cuda
    except ImportError:
        raise MissingDependency("polygraphy", "tensorrt", purpose) from None
    try:
        path = pg_cuda.wrapper().handle._name
    except Exception as e:  # noqa: BLE001 - OSError / PolygraphyException: no libcudart here
        raise EdgeqError(
            f"no CUDA runtime library (libcudart) found ({first_line(e)}); "
            "TensorRT needs an NVIDIA GPU or a Jetson"
        ) from None
    return open_cudart(path)


def open_cudart(path: str) -> Any:
    """A private ctypes handle on the CUDA runtime at ``path`` with the signatures edgeq calls
    (argtypes set here do not touch Polygraphy's handle)."""
    lib = ctypes.CDLL(path)
    vp, sz = ctypes.c_void_p, ctypes.c_size_t
    for name, args in (
        ("cudaMemcpyAsync", [vp, vp, sz, ctypes.c_int, vp]),
        ("cudaStreamSynchronize", [vp]),
        ("cudaMalloc", [ctypes.POINTER(vp), sz]),
        ("cudaFree", [vp]),
        ("cudaStreamCreate", [ctypes.POINTER(vp)]),
        ("cudaStreamDestroy", [vp]),
        ("cudaSetDevice", [ctypes.c_int]),
        ("cudaGetDeviceCount", [ctypes.POINTER(ctypes.c_int)]),
        ("cudaGetDeviceProperties", [ctypes.c_char_p, ctypes.c_int]),
        ("cudaDeviceGetAttribute", [ctypes.POINTER(ctypes.c_int), ctypes.c_int, ctypes.c_int]),
    ):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, ctypes.c_int
    return lib


class CudaDevice:
    """One CUDA device through the runtime API: buffers, a stream, its name and compute capability.

    TensorRT uses the runtime API's primary context of the current device, so ``with dev:``
    (``cudaSetDevice``) around every use is all the context handling needed.
    """

    def __init__(self, index: int = 0, cudart: Any = None) -> None:
        self.cudart = cudart if cudart is not None else load_cudart()
        count = ctypes.c_int(0)
        status = self.cudart.cudaGetDeviceCount(ctypes.byref(count))
        if status != 0 or count.value < 1:
            raise EdgeqError(
                f"no CUDA device found (cudaGetDeviceCount: error {status}); "
                "TensorRT backends need an NVIDIA GPU or a Jetson"
            )
        if not isinstance(index, int) or not 0 <= index < count.value:
            raise EdgeqError(f"CUDA device {index!r} does not exist; this machine has {count.value}")
        self.index = index
        self.check(self.cudart.cudaSetDevice(index), "cudaSetDevice")

    def check(self, status: int, what: str) -> None:
        if status != 0:
            raise EdgeqError(f"CUDA call {what} failed with error {status} on device {self.index}")

    @property
    def name(self) -> str:
        buf = ctypes.create_string_buffer(_PROPS_BYTES)
        self.check(self.cudart.cudaGetDeviceProperties(buf, self.index), "cudaGetDeviceProperties")
        return buf.raw[:256].split(b"\0", 1)[0].decode("utf-8", "replace")

    @property
    def compute_capability(self) -> str:
        major, minor = ctypes.c_int(0), ctypes.c_int(0)
        self.check(
            self.cudart.cudaDeviceGetAttribute(ctypes.byref(major), _ATTR_CC_MAJOR, self.index),
            "cudaDeviceGetAttribute",
        )
        self.check(
            self.cudart.cudaDeviceGetAttribute(ctypes.byref(minor), _ATTR_CC_MINOR, self.index),
            "cudaDeviceGetAttribute",
        )
        return f"{major.value}.{minor.value}"

    def malloc(self, nbytes: int) -> int:
        ptr = ctypes.c_void_p()
        self.check(self.cudart.cudaMalloc(ctypes.byref(ptr), int(nbytes)), f"cudaMalloc({nbytes})")
        return int(ptr.value or 0)

    def free(self, ptr: int) -> None:
        if ptr:
            self.check(self.cudart.cudaFree(ptr), "cudaFree")

    def stream(self) -> int:
        ptr = ctypes.c_void_p()
        self.check(self.cudart.cudaStreamCreate(ctypes.byref(ptr)), "cudaStreamCreate")
        return int(ptr.value or 0)

    def destroy_stream(self, stream: int) -> None:
        if stream:
            self.check(self.cudart.cudaStreamDestroy(stream), "cudaStreamDestroy")

    def __enter__(self) -> CudaDevice:
        self.check(self.cudart.cudaSetDevice(self.index), "cudaSetDevice")
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def close(self) -> None:
        """Nothing to release: the runtime API's primary context outlives the process's use of it."""


def device_facts(index: int = 0) -> Tuple[str, str]:
    """(device name, compute capability "X.Y") of CUDA device ``index``."""
    dev = CudaDevice(index)
    return dev.name, dev.compute_capability
