"""Build TensorRT engines from edgeq ONNX files, and run them. Torch-free, Python 3.8.

``build_engine`` parses the ONNX with TensorRT's parser, fixes the optimization profile to the
decision batch (min = opt = max = ``(K, 4, R, R)``, K = 16), and builds:

- ``fp16``: ``BuilderFlag.FP16`` on an fp32 ONNX;
- ``int8`` explicit: ``BuilderFlag.INT8`` (+ FP16 for the float head) on a QDQ ONNX
  (``edgeq calibrate`` or ``edgeq qat``): the scales are in the graph, no calibrator; GPU only;
- ``int8`` implicit: ``BuilderFlag.INT8`` + FP16 on an fp32 ONNX with an
  ``IInt8EntropyCalibrator2`` fed by the runtime's Preprocessor; the cache is written for reuse
  (and for ``trtexec --calib=``). Needed for DLA; deprecated from TensorRT 10.1 (warns);
- optional DLA core with GPU fallback (fp16 or implicit int8 only).

The engine, its sidecar (:mod:`edgeq.runtime.trt.engine_info`) and the calibration cache are written
atomically; :class:`edgeq.runtime.trt.runner.EngineRunner` runs them on the robot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple, Union

from ..errors import EdgeqError, first_line
from ..fileio import atomic_path, file_sha256
from ..runtime.onnx_meta import OUTPUT_NAME, read_spec
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from ..runtime.trt import compat
from ..runtime.trt.engine_info import EngineInfo, write_engine_info
from .calibrator import CalibrationBatches, Heightmap, make_entropy_calibrator, read_cache

QDQ_PRECISIONS = ("int8-qdq",)
DEFAULT_WORKSPACE = 1 << 30  # 1 GiB: plenty for FCN tactics, fits Xavier NX's 8 GB shared memory


def default_cache_path(onnx_path: Union[str, Path]) -> Path:
    """``model.onnx`` -> ``model.calib`` (the implicit-INT8 calibration cache beside it)."""
    return Path(onnx_path).with_suffix(".calib")


def resolve_int8_mode(precision: str, int8_mode: Optional[str], onnx_precision: str, dla_core: Optional[int]) -> Optional[str]:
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
            raise EdgeqError(f"--int8-mode {int8_mode} applies to --precision int8 only")
        if qdq:
            raise EdgeqError("an fp16 engine needs an fp32 ONNX, this one is a QDQ int8 model; use --precision int8")
        return None
    mode = int8_mode or ("explicit" if qdq else "implicit")
    if mode not in ("explicit", "implicit"):
        raise EdgeqError(f"int8 mode '{mode}' is not accepted; valid: explicit, implicit")
    if mode == "explicit" and not qdq:
        raise EdgeqError(
            f"explicit INT8 needs a QDQ ONNX (edgeq calibrate / edgeq qat), this one is {onnx_precision}; "
            "or use --int8-mode implicit with calibration data"
        )
    if mode == "implicit" and qdq:
        raise EdgeqError("implicit INT8 calibrates an fp32 ONNX, this one is already QDQ; use --int8-mode explicit")
    if mode == "explicit" and dla_core is not None:
        raise EdgeqError("DLA takes no explicit (QDQ) quantization; use --int8-mode implicit or --precision fp16 with --dla")
    return mode


def _parse_onnx(trt: Any, builder: Any, logger: Any, onnx_path: Path, version: Tuple[int, ...]) -> Any:
    network = builder.create_network(compat.network_flags(trt, version))
    parser = trt.OnnxParser(network, logger)
    if not parser.parse(onnx_path.read_bytes()):
        errors = [str(parser.get_error(i)) for i in range(parser.num_errors)]
        first = first_line(errors[0], limit=300) if errors else "unknown parser error"
        raise EdgeqError(f"TensorRT cannot parse '{onnx_path.name}': {first}")
    return network, parser


def _input_profile(trt: Any, builder: Any, network: Any, shape: Tuple[int, int, int, int]) -> Tuple[Optional[Any], str]:
    """The fixed batch profile (None when the ONNX input is static and already that shape)."""
    if network.num_inputs != 1 or network.num_outputs != 1:
        raise EdgeqError(f"edgeq models have 1 input and 1 output; this ONNX has {network.num_inputs} and {network.num_outputs}")
    inp = network.get_input(0)
    dims = tuple(inp.shape)
    if len(dims) != 4 or any(d not in (-1, s) for d, s in zip(dims, shape)):
        raise EdgeqError(f"ONNX input '{inp.name}' has shape {dims}; expected {shape} (or dynamic batch)")
    if -1 not in dims:
        return None, inp.name
    profile = builder.create_optimization_profile()
    profile.set_shape(inp.name, shape, shape, shape)  # the decision batch, fixed
    return profile, inp.name


def build_engine(
    onnx_path: Union[str, Path],
    engine_path: Union[str, Path],
    precision: str = "fp16",
    int8_mode: Optional[str] = None,
    calib_heightmaps: Optional[Sequence[Heightmap]] = None,
    calib_images: Optional[int] = None,
    calib_cache: Optional[Union[str, Path]] = None,
    dla_core: Optional[int] = None,
    workspace: int = DEFAULT_WORKSPACE,
    device_index: int = 0,
) -> EngineInfo:
    """Build ``engine_path`` (+ ``<engine>.json``, + cache for implicit int8); returns its facts."""
    onnx_path, engine_path = Path(onnx_path), Path(engine_path)
    spec, onnx_info = read_spec(onnx_path)
    mode = resolve_int8_mode(precision, int8_mode, str(onnx_info.get("precision", "fp32")), dla_core)
    cache = Path(calib_cache) if calib_cache is not None else (default_cache_path(engine_path) if mode == "implicit" else None)
    if mode == "implicit" and read_cache(cache) is None and not calib_heightmaps:
        raise EdgeqError(
            f"implicit INT8 needs calibration heightmaps (--calib-data DIR) or an existing cache '{cache}'"
        )
    trt = compat.import_tensorrt("building TensorRT engines")
    version = compat.tensorrt_version(trt)
    dev = compat.CudaDevice(device_index)
    shape = (spec.num_rotations, 4, spec.input_size, spec.input_size)
    logger = trt.Logger(trt.Logger.WARNING)
    calibrator = None
    try:
        with dev:
            builder = trt.Builder(logger)
            network, _parser = _parse_onnx(trt, builder, logger, onnx_path, version)
            config = builder.create_builder_config()
            compat.set_workspace(trt, config, workspace)
            profile, input_name = _input_profile(trt, builder, network, shape)
            if profile is not None:
                config.add_optimization_profile(profile)
            config.set_flag(trt.BuilderFlag.FP16)  # int8 builds too: layers left in float run fp16
            calib_facts: Dict[str, Any] = {}
            if precision == "int8":
                config.set_flag(trt.BuilderFlag.INT8)
            if mode == "implicit":
                compat.warn_if_calibrator_deprecated(version)
                batches = None
                if read_cache(cache) is None:
                    batches = CalibrationBatches(calib_heightmaps or [], Preprocessor(spec), calib_images)
                    calib_facts["images"] = len(batches)
                calibrator = make_entropy_calibrator(trt, dev.cuda, batches, cache)
                config.int8_calibrator = calibrator
                if profile is not None:
                    config.set_calibration_profile(profile)
            if dla_core is not None:
                if dla_core >= builder.num_DLA_cores:
                    raise EdgeqError(f"DLA core {dla_core} does not exist; this device has {builder.num_DLA_cores}")
                config.default_device_type = trt.DeviceType.DLA
                config.DLA_core = int(dla_core)
                config.set_flag(trt.BuilderFlag.GPU_FALLBACK)
            serialized = builder.build_serialized_network(network, config)
            if serialized is None:
                raise EdgeqError(f"TensorRT failed to build an engine from '{onnx_path.name}' (see its log above)")
            data = bytes(memoryview(serialized))
    finally:
        if calibrator is not None:
            calibrator.free()
        name, cc = dev.name, dev.compute_capability
        dev.close()
    if mode == "implicit" and cache is not None and cache.is_file():
        calib_facts["cache"] = cache.name
        calib_facts["cache_sha256"] = file_sha256(cache)
    info = EngineInfo(
        trt_version=str(trt.__version__),
        device_name=name,
        compute_capability=cc,
        precision=precision,
        int8_mode=mode,
        dla_core=dla_core,
        spec=spec.to_dict(),
        source_onnx_sha256=file_sha256(onnx_path),
        edgeq_version=_edgeq_version(),
        input_name=input_name,
        output_name=str(onnx_info.get("output_name", OUTPUT_NAME)),
        input_shape=list(shape),
        calibration=calib_facts,
    )
    with atomic_path(engine_path) as tmp:
        tmp.write_bytes(data)
    write_engine_info(engine_path, info)
    return info


def _edgeq_version() -> str:
    from .. import __version__

    return __version__


def calibration_heightmaps(spec: ModelSpec, data_dir: Optional[Union[str, Path]], n: int, seed: int = 0) -> Sequence[Heightmap]:
    """``n`` heightmaps drawn at random (``seed``) from ``data_dir``, or synthetic tabletops."""
    from ..data import Subset, SynthSource, open_source

    if not isinstance(n, int) or n < 1:
        raise EdgeqError(f"calibration image count {n!r} is not accepted; expected a positive int (paper: 500)")
    if data_dir is None:
        return SynthSource(n, seed, size=spec.heightmap_size, resolution=spec.resolution, workspace=spec.workspace)
    source = open_source(data_dir)
    return Subset(source, source.draw(min(n, len(source)), seed))


def build_engine_cli(
    onnx_path: Union[str, Path],
    engine_path: Optional[Union[str, Path]] = None,
    precision: str = "fp16",
    int8_mode: Optional[str] = None,
    calib_images: int = 500,
    calib_data: Optional[Union[str, Path]] = None,
    dla_core: Optional[int] = None,
    seed: int = 0,
) -> Tuple[Path, EngineInfo]:
    """``edgeq build-engine``: default output ``<onnx stem>.trt-<precision>.engine`` beside it."""
    onnx_path = Path(onnx_path)
    engine_path = Path(engine_path) if engine_path else onnx_path.with_name(f"{onnx_path.stem}.trt-{precision}.engine")
    if engine_path.suffix != ".engine":
        raise EdgeqError(f"engine path '{engine_path}' must end in .engine (the trt-* backends load .engine files)")
    spec, onnx_info = read_spec(onnx_path)
    mode = resolve_int8_mode(precision, int8_mode, str(onnx_info.get("precision", "fp32")), dla_core)
    heightmaps = calibration_heightmaps(spec, calib_data, calib_images, seed) if mode == "implicit" else None
    info = build_engine(onnx_path, engine_path, precision, mode, heightmaps, calib_images,
                        default_cache_path(engine_path) if mode == "implicit" else None, dla_core)
    return engine_path, info


def describe_engine(engine_path: Path, info: EngineInfo) -> str:
    """Two lines for the CLI: what was built, for which device."""
    mode = f" ({info.int8_mode})" if info.int8_mode else ""
    dla = f", DLA core {info.dla_core} + GPU fallback" if info.dla_core is not None else ""
    cal = f"; calibration cache {info.calibration['cache']}" if info.calibration.get("cache") else ""
    return (f"wrote {engine_path} ({info.precision}{mode}{dla}) and {engine_path.name}.json{cal}\n"
            f"built with TensorRT {info.trt_version} on {info.device_name} (compute {info.compute_capability}); "
            "it runs only there")
