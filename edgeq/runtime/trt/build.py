"""Build TensorRT engines from edgeq ONNX files, with Polygraphy, on the robot. Torch-free, Python 3.8.

Polygraphy (NVIDIA's, pure Python, TensorRT >= 8.5) parses the ONNX (``NetworkFromOnnxBytes``),
makes the builder config (``CreateConfig``: precision flags, the fixed decision-batch profile
min = opt = max = ``(K, 4, R, R)``, workspace pool, DLA with GPU fallback), calibrates
(``Calibrator``) and builds (``EngineBytesFromNetwork``); :func:`build_cells_engine` builds the
fp32 engine of a cells graph (TF32 off), one profile over all its inputs (crop blocks 1..max).
edgeq decides what to ask for per TensorRT version (:func:`plan_build`, see :mod:`edgeq.runtime.trt.compat`):

- ``fp32``: no lower-precision flag, and TF32 cleared (and checked cleared) in the config: the
  cells graph re-scores near-ties that FP16's rounding cannot separate (docs/design.md);

- ``fp16``: FP16 flag on the fp32 ONNX before 10.12; from 10.12 a strongly typed network of an
  fp16 copy of the ONNX (:mod:`edgeq.runtime.trt.fp16`, float32 I/O kept);
- ``int8`` explicit (a QDQ ONNX from ``edgeq calibrate`` / ``edgeq qat``): INT8 + FP16 flags
  before 10.12, a strongly typed network from 10.12; GPU only;
- ``int8`` implicit (fp32 ONNX + entropy-v2 calibration through the runtime's Preprocessor, a
  verbatim trtexec-readable cache): 8.5-10.x, a visible notice from 10.1, refused on 11;
- optional DLA core (fp16 or implicit int8) with GPU fallback.

The engine, its sidecar and the calibration cache (+ its own sidecar) are written atomically;
:class:`edgeq.runtime.trt.runner.EngineRunner` (a cells engine: ``CellsEngineRunner``) runs
them. Engines are tied to the TensorRT version and GPU that built them, so building runs on the
target: the ``trt-*`` backends build on first use from here, and ``edgeq build-engine``
(:mod:`edgeq.engine`, which adds calibration heightmaps from :mod:`edgeq.data`) calls
:func:`build_engine`.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from ...errors import EdgeqError, first_line
from ...fileio import atomic_path, file_sha256
from ..calib_batches import CalibrationBatches, Heightmap
from ..onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec
from ..preprocess import Preprocessor
from . import compat
from .calibrator import (
    check_cache,
    make_calibrator,
    read_cache,
    write_cache,
    write_cache_facts,
)
from .engine_info import EngineInfo, write_engine_info

QDQ_PRECISIONS = ("int8-qdq",)
DEFAULT_WORKSPACE = 1 << 30  # 1 GiB: plenty for FCN tactics, fits Xavier NX's 8 GB shared memory


@dataclass(frozen=True)
class EngineOptions:
    """How an engine is built: ``precision`` and ``int8_mode`` (:func:`resolve_int8_mode`), the
    ``dla_core`` (None: GPU only), the ``workspace`` pool in bytes, the CUDA ``device_index``, the
    batch profile (``batch_opt`` = k: any batch 1..K tuned for k, the float twin of a refined INT8
    model; None: batch K only) and ``rebuild``, the command that rebuilds it, kept in its sidecar
    ("" = derived from its facts)."""

    precision: str = "fp16"
    int8_mode: Optional[str] = None
    dla_core: Optional[int] = None
    workspace: int = DEFAULT_WORKSPACE
    device_index: int = 0
    batch_opt: Optional[int] = None
    rebuild: str = ""


@dataclass(frozen=True)
class Int8Calibration:
    """What implicit INT8 calibrates on: ``heightmaps`` when given (replacing an existing cache),
    at most ``images`` of them, else the ``cache`` (None: beside the engine), reused after its
    sidecar is checked; ``note`` is printed when calibration actually runs."""

    heightmaps: Optional[Sequence[Heightmap]] = None
    images: Optional[int] = None
    cache: Optional[Union[str, Path]] = None
    note: Optional[str] = None


@dataclass(frozen=True)
class CellsEnginePlan:
    """The fp32 engine of a cells graph: graph, engine, profile batches, the graph's inputs."""

    cells_graph: Path
    engine_path: Path
    batch_opt: int  # the entry's mean crop blocks per step, rounded up
    batch_max: int  # no step of the plan sends more (trt.cells_engine.batch_range)
    input_names: Tuple[str, ...]
    rebuild: str = ""  # the command that rebuilds it (kept in its sidecar)


def default_cache_path(onnx_path: Union[str, Path]) -> Path:
    """``model.onnx`` -> ``model.calib`` (the implicit-INT8 calibration cache beside it)."""
    return Path(onnx_path).with_suffix(".calib")


def resolve_int8_mode(
    precision: str, int8_mode: Optional[str], onnx_precision: str, dla_core: Optional[int]
) -> Optional[str]:
    """Check the precision / int8 mode / DLA combination for this ONNX; returns the int8 mode.

    Rules: fp16 needs an fp32 ONNX; int8 explicit needs a QDQ ONNX and no DLA; int8 implicit
    needs an fp32 ONNX. ``int8_mode=None`` picks explicit for a QDQ ONNX, implicit otherwise.
    """
    qdq = onnx_precision in QDQ_PRECISIONS
    if precision not in ("fp16", "int8"):
        raise EdgeqError(f"precision '{precision}' is not accepted; valid: fp16, int8")
    if dla_core is not None and (not isinstance(dla_core, int) or dla_core < 0):
        raise EdgeqError(f"DLA core {dla_core!r} is not accepted; expected 0 or 1 (Xavier NX has two)")
    if precision == "fp16":
        if int8_mode is not None:
            raise EdgeqError(
                f"int8_mode={int8_mode} applies to precision=int8 only", params=("int8_mode", "precision")
            )
        if qdq:
            raise EdgeqError(
                "an fp16 engine needs an fp32 ONNX, this one is a QDQ int8 model; use precision=int8",
                params=("precision",),
            )
        return None
    mode = int8_mode or ("explicit" if qdq else "implicit")
    if mode not in ("explicit", "implicit"):
        raise EdgeqError(f"int8 mode '{mode}' is not accepted; valid: explicit, implicit")
    if mode == "explicit" and not qdq:
        raise EdgeqError(
            f"explicit INT8 needs a QDQ ONNX (edgeq calibrate / edgeq qat), this one is {onnx_precision}; "
            "or use int8_mode=implicit with calibration data",
            params=("int8_mode",),
        )
    if mode == "implicit" and qdq:
        raise EdgeqError(
            "implicit INT8 calibrates an fp32 ONNX, this one is already QDQ; use int8_mode=explicit",
            params=("int8_mode",),
        )
    if mode == "explicit" and dla_core is not None:
        raise EdgeqError(
            "DLA takes no explicit (QDQ) quantization; use int8_mode=implicit or precision=fp16 "
            "with dla_core",
            params=("int8_mode", "precision", "dla_core"),
        )
    return mode


@dataclass(frozen=True)
class BuildPlan:
    """What edgeq asks TensorRT for, given the version, precision and int8 mode."""

    strongly_typed: bool  # precision from the ONNX types (10.12+)
    fp16_flag: bool  # BuilderFlag.FP16 (weakly typed only)
    int8_flag: bool  # BuilderFlag.INT8 (weakly typed only)
    convert_fp16: bool  # build from an fp16 copy of the ONNX
    calibrate: bool  # implicit INT8: a calibrator (or its cache)
    notice: Optional[str] = None  # printed before building
    tf32: bool = True  # False: BuilderFlag.TF32 cleared (fp32 arithmetic, 23-bit mantissa)


def plan_build(version: Tuple[int, ...], precision: str, int8_mode: Optional[str]) -> BuildPlan:
    """The build path for this TensorRT ``version`` (refuses implicit INT8 on 11 in one line)."""
    if int8_mode == "implicit":
        compat.refuse_implicit_int8(version)
        return BuildPlan(False, True, True, False, True, compat.implicit_int8_notice(version))
    typed = compat.strongly_typed(version)
    if precision == "fp32":
        return BuildPlan(typed, False, False, False, False, tf32=False)
    if precision == "fp16":
        return BuildPlan(typed, not typed, False, typed, False)
    return BuildPlan(typed, not typed, not typed, False, False)


def _dla_config(dla_core: int) -> Any:
    """PostprocessConfig hook: the requested DLA core (Polygraphy's CreateConfig picks core 0)."""

    def apply(builder: Any, network: Any, config: Any) -> None:
        cores = int(builder.num_DLA_cores)
        if dla_core >= cores:
            raise EdgeqError(f"DLA core {dla_core} does not exist; this device has {cores}")
        config.DLA_core = int(dla_core)

    return apply


def _no_tf32(builder: Any, network: Any, config: Any) -> None:
    """PostprocessConfig hook of an fp32 build: TF32 (a 10-bit mantissa, FP16's) cleared, and
    checked cleared before the build starts."""
    trt = compat.import_tensorrt("building TensorRT engines")
    config.clear_flag(trt.BuilderFlag.TF32)
    if config.get_flag(trt.BuilderFlag.TF32):
        raise EdgeqError("TensorRT kept TF32 on for an fp32 engine")


def profile_shapes(
    spec: Any, batch_opt: Optional[int] = None
) -> Tuple[Tuple[int, ...], Tuple[int, ...], Tuple[int, ...]]:
    """(min, opt, max) input shapes of the optimisation profile: the fixed decision batch K, or
    for a float twin (``batch_opt`` = k) any batch 1..K tuned for k rotations."""
    K, r = spec.num_rotations, spec.input_size
    full = (K, 4, r, r)
    if batch_opt is None:
        return full, full, full
    if isinstance(batch_opt, bool) or not isinstance(batch_opt, int) or not 1 <= batch_opt <= K:
        raise EdgeqError(
            f"batch_opt={batch_opt!r} is not accepted; expected the rotations to tune for, 1 .. {K}",
            params=("batch_opt",),
        )
    return (1, 4, r, r), (batch_opt, 4, r, r), full


#: One input of an optimisation profile: (name, min, opt, max shapes).
ProfileInput = Tuple[str, Tuple[int, ...], Tuple[int, ...], Tuple[int, ...]]


def _profile_covers(names: Sequence[str]) -> Any:
    """PostprocessConfig hook: every input of the parsed network has a profile entry (Polygraphy
    would fill a missing one with batch 1 for min, opt and max, silently)."""

    def check(builder: Any, network: Any, config: Any) -> None:
        have = [network.get_input(i).name for i in range(network.num_inputs)]
        if sorted(have) != sorted(names):
            raise EdgeqError(f"the network's inputs {have} are not the optimisation profile's {list(names)}")

    return check


def polygraphy_build(
    trt: Any,
    model_bytes: bytes,
    plan: BuildPlan,
    profile_inputs: Sequence[ProfileInput],
    options: EngineOptions,
    calibrator: Any,
) -> bytes:
    """Network from the ONNX bytes, config with one optimisation profile (an entry per input,
    checked to cover the network's inputs), the ``options``' workspace and DLA core, build: the
    serialized engine (Polygraphy's loaders)."""
    dla_core = options.dla_core
    from polygraphy.backend.trt import (
        CreateConfig,
        EngineBytesFromNetwork,
        NetworkFromOnnxBytes,
        PostprocessConfig,
        Profile,
    )

    network = NetworkFromOnnxBytes(model_bytes, strongly_typed=plan.strongly_typed or None)
    profile = Profile()
    for name, lo, opt, hi in profile_inputs:
        profile.add(name, min=lo, opt=opt, max=hi)
    config: Any = CreateConfig(
        fp16=plan.fp16_flag,
        int8=plan.int8_flag,
        profiles=[profile],
        calibrator=calibrator,
        memory_pool_limits={trt.MemoryPoolType.WORKSPACE: int(options.workspace)},
        use_dla=dla_core is not None,
        allow_gpu_fallback=dla_core is not None,
    )
    config = PostprocessConfig(config, _profile_covers([p[0] for p in profile_inputs]))
    if not plan.tf32:
        config = PostprocessConfig(config, _no_tf32)
    if dla_core is not None:
        config = PostprocessConfig(config, _dla_config(dla_core))
    return bytes(EngineBytesFromNetwork(network, config)())


def _run_build(trt: Any, version: Tuple[int, ...], onnx_name: str, *args: Any) -> bytes:
    """:func:`polygraphy_build` with Polygraphy's log at warnings (TensorRT's own warnings still
    show), its failures as one-line EdgeqErrors naming the version."""
    from polygraphy.exception import PolygraphyException
    from polygraphy.logger import G_LOGGER

    before, before_colors = G_LOGGER.module_severity, G_LOGGER.colors
    G_LOGGER.module_severity, G_LOGGER.colors = G_LOGGER.WARNING, False
    try:
        return polygraphy_build(trt, *args)
    except PolygraphyException as e:
        first = first_line(e, limit=300)
        raise EdgeqError(
            f"TensorRT {compat.version_text(version)} could not build '{onnx_name}': {first}"
        ) from None
    except AttributeError as e:  # a name this TensorRT lacks: say so instead of a traceback
        raise EdgeqError(
            f"TensorRT {compat.version_text(version)} lacks an API edgeq used ({e}); "
            f"edgeq supports TensorRT {compat.SUPPORTED}, please report this"
        ) from None
    finally:
        G_LOGGER.module_severity, G_LOGGER.colors = before, before_colors


def _calibration_source(
    cache: Path, heightmaps: Optional[Sequence[Heightmap]], expected: Dict[str, Any]
) -> Optional[bytes]:
    """The existing cache to reuse (checked against its sidecar), or None to calibrate afresh."""
    if heightmaps:
        if cache.is_file():
            compat.notice(f"recalibrating with the given calibration data; '{cache.name}' will be replaced")
        return None
    existing = read_cache(cache)
    if existing is None:
        raise EdgeqError(
            f"implicit INT8 needs calibration heightmaps (calib_data=DIR) or an existing cache '{cache}'",
            params=("calib_data",),
        )
    check_cache(cache, **expected)
    return existing


def build_engine(
    onnx_path: Union[str, Path],
    engine_path: Union[str, Path],
    options: EngineOptions = EngineOptions(),
    calibration: Int8Calibration = Int8Calibration(),
) -> EngineInfo:
    """Build ``engine_path`` (+ ``<engine>.json``, + cache for implicit int8) as ``options`` say;
    returns its facts. Implicit INT8 calibrates as ``calibration`` says."""
    onnx_path, engine_path = Path(onnx_path), Path(engine_path)
    precision, dla_core, batch_opt = options.precision, options.dla_core, options.batch_opt
    spec, onnx_info = read_spec(onnx_path)
    mode = resolve_int8_mode(precision, options.int8_mode, str(onnx_info.get("precision", "fp32")), dla_core)
    trt = compat.import_tensorrt("building TensorRT engines")
    version = compat.tensorrt_version(trt)
    plan = plan_build(version, precision, mode)
    dev = compat.CudaDevice(options.device_index)
    name, cc = dev.name, dev.compute_capability
    onnx_sha = file_sha256(onnx_path)
    input_name = str(onnx_info.get("input_name", INPUT_NAME))
    shape = (spec.num_rotations, 4, spec.input_size, spec.input_size)
    shapes = profile_shapes(spec, batch_opt)
    cache = Path(calibration.cache) if calibration.cache is not None else default_cache_path(engine_path)
    facts = {
        "trt_version": str(trt.__version__),
        "device_name": name,
        "compute_capability": cc,
        "source_onnx_sha256": onnx_sha,
    }
    calib_facts: Dict[str, Any] = {}
    existing = _calibration_source(cache, calibration.heightmaps, facts) if plan.calibrate else None
    if plan.notice:
        compat.notice(plan.notice)
    if calibration.note and existing is None and plan.calibrate:
        compat.notice(calibration.note)
    model_bytes = onnx_path.read_bytes()
    if plan.convert_fp16:
        from .fp16 import to_fp16_bytes

        model_bytes = to_fp16_bytes(model_bytes, onnx_path.name)
    with tempfile.TemporaryDirectory(prefix=".edgeq-calib-", dir=str(engine_path.parent)) as scratch:
        scratch_cache = Path(scratch) / "cache"
        calibrator = batches = None
        if plan.calibrate:
            if existing is not None:
                scratch_cache.write_bytes(existing)
            else:
                batches = CalibrationBatches(
                    calibration.heightmaps or [], Preprocessor(spec), calibration.images
                )
                calib_facts["images"] = len(batches)
            calibrator = make_calibrator(batches, input_name, scratch_cache)
        with dev:
            data = _run_build(
                trt,
                version,
                onnx_path.name,
                model_bytes,
                plan,
                [(input_name,) + tuple(shapes)],
                options,
                calibrator,
            )
        if batches is not None:
            made = read_cache(scratch_cache)
            if made is None:
                raise EdgeqError(f"TensorRT wrote no calibration cache while building '{engine_path.name}'")
            write_cache(cache, made)
            write_cache_facts(cache, dict(facts, images=len(batches), spec=spec.to_dict()))
    if plan.calibrate:
        calib_facts.update(cache=cache.name, cache_sha256=file_sha256(cache), reused=existing is not None)
    info = EngineInfo(
        trt_version=str(trt.__version__),
        device_name=name,
        compute_capability=cc,
        precision=precision,
        int8_mode=mode,
        dla_core=dla_core,
        spec=spec.to_dict(),
        source_onnx_sha256=onnx_sha,
        edgeq_version=_edgeq_version(),
        input_name=input_name,
        output_name=str(onnx_info.get("output_name", OUTPUT_NAME)),
        input_shape=list(shape),
        calibration=calib_facts,
        batch_range=[shapes[0][0], shapes[1][0], shapes[2][0]] if batch_opt is not None else [],
        rebuild=options.rebuild,
    )
    with atomic_path(engine_path) as tmp:
        tmp.write_bytes(data)
    write_engine_info(engine_path, info)
    return info


def _graph_io(path: Path) -> Tuple[List[Tuple[str, List[Any]]], List[Tuple[str, List[Any]]]]:
    """(name, dims) of an ONNX graph's inputs and outputs, read by ONNX Runtime (dims: an int, or
    a name / None for a dynamic axis)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise EdgeqError("onnxruntime is not installed; install it with: pip install onnxruntime") from None
    try:
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise EdgeqError(f"'{path.name}' is not a loadable ONNX model: {first_line(e)}") from None
    return (
        [(i.name, list(i.shape)) for i in sess.get_inputs()],
        [(o.name, list(o.shape)) for o in sess.get_outputs()],
    )


def _fixed(dims: Sequence[Any]) -> bool:
    return all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in dims)


def cells_profile(
    inputs: Sequence[Tuple[str, Sequence[Any]]], opt: int, hi: int, where: str
) -> List[ProfileInput]:
    """The one optimisation profile of a graph whose inputs share a dynamic batch axis (the cells
    graph: crops and masks): every input ``(1 | opt | hi, *its fixed dims)``."""
    for v in (opt, hi):
        if isinstance(v, bool) or not isinstance(v, int):
            raise EdgeqError(f"'{where}': profile batch {v!r} is not a whole number")
    if not 1 <= opt <= hi:
        raise EdgeqError(f"'{where}': profile batch opt {opt}, max {hi}; expected 1 <= opt <= max")
    out: List[ProfileInput] = []
    for name, dims in inputs:
        if not dims or _fixed(dims[:1]) or not _fixed(dims[1:]):
            raise EdgeqError(
                f"'{where}': input '{name}' has shape {list(dims)}; the inputs of a cells graph have a "
                "dynamic batch axis first and fixed dims after it"
            )
        rest = tuple(int(d) for d in dims[1:])
        out.append((name, (1,) + rest, (opt,) + rest, (hi,) + rest))
    return out


def build_cells_engine(
    plan: CellsEnginePlan, workspace: int = DEFAULT_WORKSPACE, device_index: int = 0
) -> EngineInfo:
    """The fp32 engine of a cells graph, TF32 off (``edgeq build-engine --refine``): one optimisation
    profile whose batch axis runs ``1 .. plan.batch_max`` on every input, tuned for
    ``plan.batch_opt``; ``plan.input_names`` (the refine plan's, in order) are checked against the
    graph's. Writes the engine and its sidecar (inputs and profile recorded); returns its facts."""
    from ..onnx_meta import parse_metadata, read_metadata_map

    cells_onnx, engine_path = Path(plan.cells_graph), Path(plan.engine_path)
    batch_opt, batch_max, input_names = plan.batch_opt, plan.batch_max, plan.input_names
    where = cells_onnx.name
    spec, meta = parse_metadata(read_metadata_map(cells_onnx), f"'{where}'")
    if meta.get("kind") != "cells":
        raise EdgeqError(f"'{where}' is not an edgeq cells graph (its edgeq.info has no kind 'cells')")
    inputs, outputs = _graph_io(cells_onnx)
    if [n for n, _ in inputs] != list(input_names):
        raise EdgeqError(
            f"'{where}' takes inputs {[n for n, _ in inputs]}; its geometry needs {list(input_names)}"
        )
    if len(outputs) != 1 or not outputs[0][1] or not _fixed(outputs[0][1][1:]):
        raise EdgeqError(f"'{where}' has outputs {outputs}; a cells graph has one (n, 2, m, m) output")
    profile = cells_profile(inputs, batch_opt, batch_max, where)
    trt = compat.import_tensorrt("building TensorRT engines")
    version = compat.tensorrt_version(trt)
    fp32 = plan_build(version, "fp32", None)
    options = EngineOptions(precision="fp32", workspace=workspace, device_index=device_index)
    dev = compat.CudaDevice(device_index)
    model_bytes = cells_onnx.read_bytes()
    with dev:
        data = _run_build(trt, version, where, model_bytes, fp32, profile, options, None)
    out_name, out_dims = outputs[0]
    info = EngineInfo(
        trt_version=str(trt.__version__),
        device_name=dev.name,
        compute_capability=dev.compute_capability,
        precision="fp32",
        int8_mode=None,
        dla_core=None,
        spec=spec.to_dict(),
        source_onnx_sha256=file_sha256(cells_onnx),
        edgeq_version=_edgeq_version(),
        input_name=profile[0][0],
        output_name=out_name,
        input_shape=list(profile[0][3]),
        batch_range=[1, batch_opt, batch_max],
        profile=[{"name": n, "min": list(lo), "opt": list(o), "max": list(h)} for n, lo, o, h in profile],
        output_shape=[batch_max] + [int(d) for d in out_dims[1:]],
        rebuild=plan.rebuild,
    )
    with atomic_path(engine_path) as tmp:
        tmp.write_bytes(data)
    write_engine_info(engine_path, info)
    return info


def _edgeq_version() -> str:
    from ...version import __version__

    return __version__
