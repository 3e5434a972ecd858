"""The backend table: every way edgeq can run a network, chosen by name.

One row per backend: the module and class that implement it (imported only when the backend is
used), the pip extra that installs its library, the model files it takes, and a description.
``auto`` picks the fastest backend that can start here for a file, by one rule (:func:`choose`),
which :func:`open_backend` (the Runtime), ``edgeq bench`` and ``edgeq backends --explain`` all
follow; the options are checked against the row actually built. The public names: the table
:data:`BACKENDS`, a row by name :func:`backend_info`, what a name means for a file
:func:`choose`, and a backend built on a file :func:`open_backend` (a decision model, or a graph
of named inputs such as the cells graph). A backend whose library is
missing still appears here and fails when it is built, with :class:`~edgeq.errors.MissingDependency`
naming the extra. The two pieces of toolchain code the table needs (the checkpoint reader of the
torch rows, the torch2trt conversion) are registered by the toolchain in :mod:`edgeq.providers`:
this package imports nothing above the runtime. Torch-free, Python 3.8 compatible.

Adding a backend: write ``edgeq/runtime/backends/<module>.py`` with a
:class:`~edgeq.runtime.backends.base.Backend` subclass and add its row to :data:`BACKENDS`; the
Runtime and ``edgeq bench`` pick it up.
A class may define ``read_spec(path) -> (ModelSpec, info dict)`` as a classmethod for file types
other than ``.onnx`` (``.pt`` / ``.pth`` checkpoints and VPG snapshots are handled here).
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Mapping, Optional, Tuple, Type, TypeVar, Union

from ... import providers
from ...errors import EdgeqError, MissingDependency, choice_error, first_line
from ...fileio import check_regular
from ..spec import ModelSpec

if (
    TYPE_CHECKING
):  # the classes import base.py; the table only names it (base asks the table for install hints)
    from .base import Backend

T = TypeVar("T")
FP32 = "fp32"
INT8 = "int8-qdq"
#: Checkpoint files torch loads: edgeq's ``.pt`` and VPG's ``snapshot-*.reinforcement.pth``.
TORCH_FILES = (".pt", ".pth")
#: Every model file a backend loads: checkpoints, ONNX files, TensorRT engines (see :func:`file_kind`).
MODEL_FILES = TORCH_FILES + (".onnx", ".engine")


@dataclass(frozen=True)
class BackendInfo:
    """One row of the backend table."""

    name: str
    module: str  # inside edgeq.runtime.backends
    cls: str
    library: str  # import name of the library it needs (availability check)
    extra: str  # pip extra of edgeq that installs it ("" = a core dependency)
    suffixes: Tuple[str, ...]  # model files it loads
    precisions: Tuple[str, ...]  # edgeq.info precisions it runs (ONNX files)
    description: str
    install: str = ""  # how to install the library when no pip extra can (torch2trt: from source)

    def available(self) -> bool:
        """Whether the library can be imported here (does not import it)."""
        try:
            return importlib.util.find_spec(self.library) is not None
        except (ImportError, ValueError):
            return False

    def load_class(self) -> Type[Backend]:
        mod = importlib.import_module(f"{__name__}.{self.module}")
        return getattr(mod, self.cls)

    def why_not(self) -> Optional[str]:
        """Why this backend cannot start here (one line), or None when it can as far as is known.

        Beyond "is the library installed", a class may define ``probe() -> Optional[str]`` (the
        TensorRT rows check the version and for a CUDA device; torch2trt that it imports).
        """
        if not self.available():
            return f"{self.library} is not installed ({install_hint(self)})"
        probe = getattr(self.load_class(), "probe", None)
        return probe() if probe is not None else None

    def float_precision(self) -> Optional[str]:
        """The precision this row computes float layers at here, read back from its library
        (``f32``, ``bf16`` ...); None when it cannot start here or it is not known."""
        if self.why_not() is not None:
            return None
        try:
            return self.load_class().float_precision()
        except Exception:  # noqa: BLE001 - a library that starts but cannot compile a one-op model
            return None


BACKENDS: Tuple[BackendInfo, ...] = (
    BackendInfo(
        "torch",
        "torch_backend",
        "TorchBackend",
        "torch",
        "tools",
        TORCH_FILES,
        (FP32,),
        "PyTorch eager fp32, batched (the reference); edgeq checkpoint .pt or VPG snapshot .pth",
    ),
    BackendInfo(
        "vpg-loop",
        "torch_backend",
        "VPGLoopBackend",
        "torch",
        "tools",
        TORCH_FILES,
        (FP32,),
        "PyTorch eager fp32, 16 sequential batch-1 passes as VPG runs (the baseline)",
    ),
    BackendInfo(
        "torch-bf16",
        "torch_backend",
        "TorchBF16Backend",
        "torch",
        "tools",
        TORCH_FILES,
        (FP32,),
        "PyTorch eager under bf16 autocast, batched (a bench peer: AMX where the CPU has it)",
    ),
    BackendInfo(
        "ort-fp32",
        "ort_backend",
        "OrtBackend",
        "onnxruntime",
        "",
        (".onnx",),
        (FP32,),
        "ONNX Runtime fp32 (CUDA EP when present, else CPU)",
    ),
    BackendInfo(
        "ort-int8",
        "ort_backend",
        "OrtBackend",
        "onnxruntime",
        "",
        (".onnx",),
        (INT8,),
        "ONNX Runtime INT8 on a QDQ .onnx (CUDA EP when present, else CPU)",
    ),
    BackendInfo(
        "openvino",
        "openvino_backend",
        "OpenVINOBackend",
        "openvino",
        "openvino",
        (".onnx",),
        (INT8, FP32),
        "OpenVINO CPU, runs a QDQ INT8 or fp32 .onnx",
    ),
    BackendInfo(
        "openvino-bf16",
        "openvino_backend",
        "OpenVINOBF16Backend",
        "openvino",
        "openvino",
        (".onnx",),
        (FP32,),
        "OpenVINO CPU, an fp32 .onnx with float layers at bf16 (the library's default where the CPU "
        "has bf16 units; a bench peer)",
    ),
    BackendInfo(
        "trt-fp16",
        "tensorrt_backend",
        "TensorRTBackend",
        "tensorrt",
        "tensorrt",
        (".onnx", ".engine"),
        (FP32,),
        "TensorRT FP16 engine (NVIDIA GPU / Jetson)",
    ),
    BackendInfo(
        "trt-int8",
        "tensorrt_backend",
        "TensorRTBackend",
        "tensorrt",
        "tensorrt",
        (".onnx", ".engine"),
        (INT8, FP32),
        "TensorRT INT8 engine: explicit (QDQ) or implicit (calibration cache)",
    ),
    BackendInfo(
        "trt-fp32",
        "tensorrt_backend",
        "TensorRTBackend",
        "tensorrt",
        "tensorrt",
        (".engine",),
        (FP32,),
        "TensorRT fp32 engine, TF32 off (the cells graph's engine of build-engine --refine)",
    ),
    BackendInfo(
        "torch2trt",
        "torch2trt_backend",
        "Torch2TRTBackend",
        "torch2trt",
        "",
        TORCH_FILES,
        (FP32,),
        "torch2trt TRTModule built from a checkpoint (NVIDIA GPU / Jetson)",
        "from source: github.com/NVIDIA-AI-IOT/torch2trt (see runtimes/jetson-xavier-nx/README.md)",
    ),
)

_BY_NAME: Dict[str, BackendInfo] = {b.name: b for b in BACKENDS}

#: ``edgeq.info`` kind of a graph of several named inputs (the cells graph), opened by every
#: backend like a model (:meth:`~edgeq.runtime.backends.base.Backend._graph_io`).
GRAPH_KIND = "cells"

#: ``auto``'s preference per model file kind, fastest first.
AUTO_ORDER: Dict[str, Tuple[str, ...]] = {
    ".pt": ("torch",),
    INT8: ("trt-int8", "openvino", "ort-int8"),
    FP32: ("openvino", "ort-fp32"),  # auto never lowers precision (no trt-fp16 for an fp32 file)
    "engine-fp16": ("trt-fp16",),  # an engine runs at the precision it was built for
    "engine-int8": ("trt-int8",),
    "engine-fp32": ("trt-fp32",),
}


def backend_info(name: str) -> BackendInfo:
    """The table row of ``name``; one-line error with a did-you-mean for unknown names."""
    key = name.strip().lower() if isinstance(name, str) else name
    if key not in _BY_NAME:
        raise choice_error("backend", name, ["auto"] + list(_BY_NAME))
    return _BY_NAME[key]


def missing(
    info: BackendInfo, library: Optional[str] = None, pip_name: Optional[str] = None
) -> MissingDependency:
    """The MissingDependency error of a backend whose library failed to import."""
    lib = library or info.library
    err = MissingDependency(lib, info.extra or "tools", f"backend '{info.name}'")
    if info.install and lib == info.library:  # not on the package index
        err.args = (f"{lib} is not installed (needed for backend '{info.name}'); install it {info.install}",)
    elif not info.extra:  # a core dependency: no extra installs it, pip install does
        err.args = (
            f"{lib} is not installed (needed for backend '{info.name}'); install it with: pip install "
            f"{pip_name or lib}",
        )
    return err


def install_hint(info: BackendInfo) -> str:
    """How to install a backend's library: its extra, a pip name, or the row's own words."""
    if info.install:
        return info.install
    return f"pip install 'edgeq[{info.extra}]'" if info.extra else f"pip install {info.library}"


def model_precision(path: Union[str, Path]) -> str:
    """``fp32`` or ``int8-qdq`` from an .onnx file's edgeq.info (``fp32`` when unstated); ``.pt`` -> fp32."""
    path = Path(path)
    if path.suffix.lower() != ".onnx":
        return FP32
    from ..onnx_meta import read_spec

    _, info = read_spec(path)
    return str(info.get("precision", FP32))


def file_kind(path: Union[str, Path]) -> str:
    """What a model file is, the one rule ``auto`` (:func:`resolve`, :func:`candidates`) orders
    backends by: ``.pt`` for a checkpoint (``.pt``, ``.pth``), an ``.onnx`` file's precision
    (``fp32`` / ``int8-qdq``), ``engine-<precision>`` for a TensorRT engine (from its sidecar)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in TORCH_FILES:
        return ".pt"
    if suffix == ".onnx":
        return model_precision(path)
    if suffix == ".engine":
        from ..trt.engine_info import read_engine_info

        return f"engine-{read_engine_info(path).precision}"
    raise EdgeqError(
        f"cannot choose a backend for '{path.name}'; give a {', '.join(MODEL_FILES)} file, or name a backend"
    )


def check_threads(threads: Optional[int]) -> Optional[int]:
    """The one bound on ``threads`` (1 .. MAX_THREADS, or None: the library default), checked
    before any work: a huge count allocates a thread pool (and its stacks). Returns it as an int
    (``np.int64(2)`` -> 2: what backends and records are given) or None."""
    if threads is None:
        return None
    from ..bounds import MAX_THREADS, whole

    return whole("threads", threads, 1, MAX_THREADS, "(or None: the library default)")


def check_options(info: BackendInfo, options: Mapping[str, Any]) -> None:
    """Refuse keyword options the row's class does not read (each class lists its own ``OPTIONS``)."""
    allowed = tuple(info.load_class().OPTIONS)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise EdgeqError(
            f"unknown option(s) {', '.join(unknown)} for backend '{info.name}'; "
            f"it accepts: {', '.join(allowed) or 'none'}"
        )


@dataclass(frozen=True)
class Choice:
    """The row a backend name means for a model file here (:func:`choose`), and why."""

    info: BackendInfo
    #: for ``auto``: ``auto chose openvino (measured ...); skipped trt-int8 (...)``; "" for a named row
    note: str = ""


def _named(name: str, path: Path) -> BackendInfo:
    info = backend_info(name)
    suffix = path.suffix.lower()
    if suffix not in info.suffixes:
        others = ", ".join(b.name for b in BACKENDS if suffix in b.suffixes) or "none"
        raise EdgeqError(
            f"backend '{info.name}' loads {'/'.join(info.suffixes)} files, not '{path.name}'; "
            f"backends for {suffix or 'this file'}: {others}"
        )
    return info


def _is_auto(name: Any) -> bool:
    return isinstance(name, str) and name.strip().lower() == "auto"


def _short(e: BaseException) -> str:
    text = first_line(e, limit=1000)
    return text if len(text) <= 160 else text[:157] + "..."


def _cannot_start(info: BackendInfo) -> Optional[str]:
    """:meth:`BackendInfo.why_not` in the few words of auto's note."""
    if not info.available():
        return f"{info.library} not installed"
    why = info.why_not()
    return None if why is None else _short(EdgeqError(why))


def _auto_order(
    model_path: Optional[Path], kind: Optional[str], threads: Optional[int], options: Dict[str, Any]
) -> Tuple[List[BackendInfo], str]:
    """auto's rows in the order it tries them, and how that order was set: the rule order of the
    file's kind (:data:`AUTO_ORDER`), its CPU rows fastest first as measured here (:mod:`.autotune`)."""
    if model_path is None:  # no file yet (``edgeq bench --arch``): the rule order of ``kind``
        if kind not in AUTO_ORDER:
            raise choice_error("file kind", kind, list(AUTO_ORDER))
        return [_BY_NAME[n] for n in AUTO_ORDER[kind]], ""
    rows = [_BY_NAME[n] for n in AUTO_ORDER.get(kind or file_kind(model_path), ())]
    from .autotune import tuned_order

    return tuned_order(model_path, rows, threads, options, _measured_row)


def _first_that_starts(
    what: str,
    order: List[BackendInfo],
    tune_note: str,
    options: Dict[str, Any],
    start: Callable[[BackendInfo], T],
) -> Tuple[BackendInfo, T, str]:
    """auto's one rule: the first row of ``order`` that can start here and whose ``start`` does not
    fail; its options are checked before it starts (an unknown option is an error, not a skip)."""
    skipped: List[str] = []
    for info in order:
        why = _cannot_start(info)
        if why is None:
            check_options(info, options)
            try:
                made = start(info)
            except EdgeqError as e:  # MissingDependency included: cannot start here, try the next
                why = _short(e)
            else:
                note = (
                    f"auto chose {info.name}"
                    + (f" ({tune_note})" if tune_note else "")
                    + (f"; skipped {'; '.join(skipped)}" if skipped else "")
                )
                return info, made, note
        skipped.append(f"{info.name} ({why})")
    wanted = ", ".join(f"{b.name} ({install_hint(b)})" for b in order)
    raise EdgeqError(
        f"no backend can run {what} here: {'; '.join(skipped) or 'none listed'}; install one of: {wanted}"
    )


def choose(
    name: str,
    model_path: Optional[Union[str, Path]],
    threads: Optional[int] = None,
    options: Optional[Mapping[str, Any]] = None,
    kind: Optional[str] = None,
) -> Choice:
    """What backend ``name`` means for ``model_path`` here: the one rule that :func:`open_backend`,
    the Runtime, ``edgeq bench`` and ``edgeq backends --explain`` all follow.

    A named row: that row, when it loads files of this suffix. ``auto``: the rows of the file's
    kind (:func:`file_kind`; ``kind`` when there is no file yet, e.g. ``fp32``), CPU rows in the
    order measured on this machine (:mod:`.autotune`), and the first that can start here (library
    installed, its probe passes); :attr:`Choice.note` says why, and what it skipped. ``options``
    (when given) are checked against the row chosen."""
    opts = dict(options or {})
    threads = check_threads(threads)
    path = Path(model_path) if model_path is not None else None
    if not _is_auto(name):
        if path is None:
            raise EdgeqError(f"backend '{name}' needs a model file to check what it loads")
        info = _named(name, path)
        check_options(info, opts)
        return Choice(info)
    order, tune_note = _auto_order(path, kind, threads, opts)
    what = f"'{path.name}'" if path is not None else f"an {kind} model"
    info, _, note = _first_that_starts(what, order, tune_note, opts, lambda i: None)
    return Choice(info, note)


def candidates(model_path: Union[str, Path]) -> List[BackendInfo]:
    """``auto``'s rows for ``model_path``, in rule order (before any measurement)."""
    return [_BY_NAME[n] for n in AUTO_ORDER.get(file_kind(model_path), ())]


def explain(model_path: Optional[Union[str, Path]] = None) -> List[str]:
    """Lines for ``edgeq backends --explain``: each row, whether it can start and why not; auto's order."""
    lines = []
    for b in BACKENDS:
        why = b.why_not()
        lines.append(f"{b.name:<10} {'can start' if why is None else 'cannot start: ' + why}")
    kinds = {".pt": "a checkpoint .pt", FP32: "an fp32 .onnx", INT8: "an int8-qdq .onnx"}
    for kind, order in AUTO_ORDER.items():
        try:
            first = choose("auto", None, kind=kind).info.name
        except EdgeqError:
            first = "none"
        lines.append(f"auto for {kinds.get(kind, kind)}: tries {' > '.join(order)}; here it picks {first}")
    if model_path is not None:
        names = [b.name for b in candidates(model_path)]
        lines.append(f"auto for '{Path(model_path).name}': tries {' > '.join(names)}")
    from .autotune import explain_lines  # the CPU's int8 class; auto's measured choice

    return lines + explain_lines(
        Path(model_path) if model_path is not None else None,
        candidates(model_path) if model_path is not None else (),
    )


def _provided(role: str, info: BackendInfo) -> Any:
    """The toolchain's function for ``role`` (:mod:`edgeq.providers`); the backend's install hint
    when the library it needs is missing, one line saying what to import when none is registered."""
    try:
        fn = providers.get(role)
    except ImportError as e:
        top = (getattr(e, "name", None) or info.library).split(".")[0]
        if top == "edgeq":  # the toolchain itself is broken: not a missing library
            raise
        raise missing(info, library=top if top != info.library else None) from None
    if fn is None:
        raise EdgeqError(
            f"backend '{info.name}' needs {providers.ROLES[role]}, and none is registered: "
            f"import edgeq (or that module) first, with torch installed ({install_hint(info)})"
        )
    return fn


def read_model_spec(info: BackendInfo, model_path: Union[str, Path]) -> Tuple[ModelSpec, Dict[str, Any]]:
    """(spec, info dict) of a model file for backend ``info``; ``.pt`` needs the toolchain's checkpoint
    reader (torch), found through :mod:`edgeq.providers`."""
    path = Path(model_path)
    check_regular(path, "model file")  # a FIFO or a folder is named as what it is
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        return _onnx_spec(path)
    if suffix in TORCH_FILES:
        ckpt = _provided("checkpoint", info)(path)
        return ckpt.spec, {"precision": FP32, "checkpoint": ckpt}
    cls = info.load_class()
    reader = getattr(cls, "read_spec", None)
    if reader is None:
        raise EdgeqError(f"backend '{info.name}' cannot read the spec of '{path.name}'")
    return reader(path)


def _onnx_spec(path: Path) -> Tuple[ModelSpec, Dict[str, Any]]:
    """An .onnx file's (spec, info): a decision model's graph checked against its spec
    (:func:`~edgeq.runtime.onnx_meta.read_spec`); a graph of named inputs (``edgeq.info`` kind
    ``cells``: the twin's spec, its inputs and outputs read by the backend, its sha256 checked
    by the file set that names it) as its metadata says."""
    from ..onnx_meta import parse_metadata, read_metadata_map, read_spec

    try:
        return read_spec(path)
    except EdgeqError:
        try:
            spec, info = parse_metadata(read_metadata_map(path), f"'{path}'")
        except EdgeqError:
            spec, info = None, {}
        if spec is None or info.get("kind") != GRAPH_KIND:
            raise
        return spec, info


def open_backend(
    name: str, model_path: Union[str, Path], threads: Optional[int] = None, **options: Any
) -> Tuple[Backend, ModelSpec, Dict[str, Any]]:
    """Build backend ``name`` (or ``auto``) on ``model_path``: (backend, spec, file info).

    The row built is the row :func:`choose` picks, and ``options`` are checked against that row
    before anything is built (one line: ``unknown option(s) ... for backend '...'; it accepts:
    ...``). ``auto`` falls back to its next row when one cannot start here (library missing, no
    GPU, unsupported TensorRT, a build that fails); the backend's :attr:`~.base.Backend.auto_note`
    (shown by ``describe()``) says which it chose and why the others were skipped."""
    threads = check_threads(threads)
    if not _is_auto(name):
        return _build(choose(name, model_path, options=options).info, model_path, threads, options)
    path = Path(model_path)
    check_regular(path, "model file")  # a FIFO or a folder is named as what it is
    order, tune_note = _auto_order(path, None, threads, options)
    _, made, note = _first_that_starts(
        f"'{path.name}'", order, tune_note, options, lambda info: _build(info, path, threads, options)
    )
    made[0].auto_note = note
    return made


def _build(
    info: BackendInfo, model_path: Union[str, Path], threads: Optional[int], options: Dict[str, Any]
) -> Tuple[Backend, ModelSpec, Dict[str, Any]]:
    spec, meta = read_model_spec(info, model_path)
    cls = info.load_class()
    loaded = meta.pop("checkpoint", None)  # already read: spare the backend a second load
    backend = cls(Path(model_path), spec, threads, name=info.name, file_info=meta, loaded=loaded, **options)
    from ..cpu import note_saturation  # one line when this CPU class changes an 8-bit-weight file's numbers

    note_saturation(model_path, meta, info.name)
    return backend, spec, meta


def _measured_row(
    info: BackendInfo, model_path: Path, threads: Optional[int], options: Dict[str, Any]
) -> Tuple[Backend, ModelSpec, Dict[str, Any]]:
    """What :mod:`.autotune` builds to time a row: the row, its options checked like any other start."""
    check_options(info, options)
    return _build(info, model_path, threads, options)


__all__ = [
    "AUTO_ORDER",
    "BACKENDS",
    "BackendInfo",
    "Choice",
    "backend_info",
    "candidates",
    "check_options",
    "check_threads",
    "choose",
    "explain",
    "file_kind",
    "install_hint",
    "missing",
    "model_precision",
    "open_backend",
]
