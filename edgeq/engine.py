"""``edgeq build-engine``: the toolchain's side of building a TensorRT engine on the target.

Building itself runs on the robot and lives in the runtime (:func:`edgeq.runtime.trt.build.build_engine`,
which the ``trt-*`` backends also call on first use). What this module adds is what only the
command needs: the default engine path and, for implicit INT8, the calibration heightmaps drawn
by :func:`edgeq.data.calibration_set` (a heightmap folder, or synthetic tabletops with a notice),
and for ``--refine`` the INT8 file's float twin and cells graph, checked before the first build.
Torch-free (numpy, OpenCV; TensorRT and Polygraphy when it builds), Python 3.8 compatible.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Optional, Tuple, Union

from .data.calibration import calibration_set
from .errors import EdgeqError
from .runtime.onnx_meta import read_spec
from .runtime.trt.build import (
    CellsEnginePlan,
    EngineOptions,
    Int8Calibration,
    build_engine,
    default_cache_path,
    resolve_int8_mode,
)
from .runtime.trt.calibrator import read_cache
from .runtime.trt.engine_info import EngineInfo, refine_command


def default_engine_path(onnx_path: Union[str, Path], precision: str) -> Path:
    """``<onnx stem>.trt-<precision>.engine`` beside the ONNX file."""
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(f"{onnx_path.stem}.trt-{precision}.engine")


def build_engine_cli(
    onnx_path: Union[str, Path],
    engine_path: Optional[Union[str, Path]],
    options: EngineOptions,
    calib_data: Optional[Union[str, Path]] = None,
    calib_images: int = 500,
    seed: int = 0,
) -> Tuple[Path, EngineInfo]:
    """``edgeq build-engine``: default output ``<onnx stem>.trt-<precision>.engine`` beside it.

    Implicit INT8: ``calib_data`` (``--calib-data``) always (re)calibrates, on ``calib_images``
    heightmaps drawn with ``seed``; without it an existing cache is reused (checked), and with no
    cache edgeq calibrates on synthetic tabletops (with a notice).
    """
    onnx_path = Path(onnx_path)
    engine_path = Path(engine_path) if engine_path else default_engine_path(onnx_path, options.precision)
    if engine_path.suffix != ".engine":
        raise EdgeqError(
            f"engine path '{engine_path}' must end in .engine (the trt-* backends load .engine files)"
        )
    spec, onnx_info = read_spec(onnx_path)
    onnx_precision = str(onnx_info.get("precision", "fp32"))
    mode = resolve_int8_mode(options.precision, options.int8_mode, onnx_precision, options.dla_core)
    cache = default_cache_path(engine_path)
    heightmaps, note = None, None
    if mode == "implicit" and (calib_data is not None or read_cache(cache) is None):
        if calib_data is None:
            note = (
                "no calibration data (--data): calibrating on synthetic tabletops; "
                "real heightmaps calibrate better"
            )
        heightmaps = calibration_set(calib_data, spec, calib_images, seed)
    calibration = Int8Calibration(heightmaps, calib_images, cache if mode == "implicit" else None, note)
    info = build_engine(onnx_path, engine_path, replace(options, int8_mode=mode), calibration)
    return engine_path, info


def describe_engine(engine_path: Path, info: EngineInfo) -> str:
    """Two lines for the CLI: what was built, for which device."""
    mode = f" ({info.int8_mode})" if info.int8_mode else ""
    dla = f", DLA core {info.dla_core} + GPU fallback" if info.dla_core is not None else ""
    cal = ""
    if info.calibration.get("cache"):
        how = (
            "reused"
            if info.calibration.get("reused")
            else f"calibrated on {info.calibration.get('images')} heightmaps"
        )
        cal = f"; calibration cache {info.calibration['cache']} ({how})"
    if info.profile:
        lo, opt, hi = info.batch_range
        cal += f"; {len(info.profile)} inputs, crop blocks {lo}..{hi} (tuned for {opt})"
    return (
        f"wrote {engine_path} ({info.precision}{mode}{dla}) and {engine_path.name}.json{cal}\n"
        f"built with TensorRT {info.trt_version} on {info.device_name} (compute {info.compute_capability}); "
        "it runs only there"
    )


def twin_engine_plan(int8_onnx: Union[str, Path], batch_opt: int) -> Tuple[Path, Path, int, str]:
    """(twin ONNX, its engine path, k, the command that rebuilds it) for ``build-engine --refine
    k``; checked before any build by
    the refine room's one check (:mod:`edgeq.runtime.refine.twin`): the file is INT8 and names a
    float twin that lies beside it with the recorded sha256."""
    from .runtime.refine.twin import open_file_set

    int8_onnx = Path(int8_onnx)
    spec, info = read_spec(int8_onnx)
    if not str(info.get("precision", "")).startswith("int8"):
        raise EdgeqError(
            f"batch_opt builds the float twin of an INT8 file; '{int8_onnx.name}' is "
            f"{info.get('precision', 'fp32')}",
            params=("batch_opt",),
        )
    twin = open_file_set(int8_onnx, info, spec, with_cells=False).twin
    if (
        isinstance(batch_opt, bool)
        or not isinstance(batch_opt, int)
        or not 1 <= batch_opt <= spec.num_rotations
    ):
        raise EdgeqError(
            f"batch_opt={batch_opt!r} is not accepted; expected the rotations to tune for, "
            f"1 .. {spec.num_rotations}",
            params=("batch_opt",),
        )
    # the name the trt-fp16 backend looks for beside its ONNX (TensorRTBackend._engine_for_onnx)
    engine = twin.with_name(f"{twin.stem}.trt-fp16.engine")
    return twin, engine, batch_opt, refine_command(int8_onnx.name, batch_opt)


def build_twin_engine(
    twin: Path, engine_path: Path, batch_opt: int, rebuild: str = ""
) -> Tuple[Path, EngineInfo]:
    """The float twin's FP16 engine for 1..K rotations, tuned for ``batch_opt``; ``rebuild``: the
    command that rebuilds it, kept in its sidecar."""
    options = EngineOptions(precision="fp16", batch_opt=batch_opt, rebuild=rebuild)
    return engine_path, build_engine(twin, engine_path, options)


def cells_engine_plan(int8_onnx: Union[str, Path], k: Optional[int] = None) -> Optional[CellsEnginePlan]:
    """The cells engine ``build-engine --refine`` builds for this INT8 file, checked before any
    build like the twin (the graph lies beside the file with the recorded sha256, its geometry
    fits the file); None when the file has no cells rule (whole-rotation re-scoring only). ``k``:
    the ``--refine`` value, for the command that rebuilds it (default: the file's)."""
    from .runtime.refine.cells import CellPlan
    from .runtime.refine.twin import open_file_set, refine_record
    from .runtime.trt.cells_engine import batch_range, engine_path

    int8_onnx = Path(int8_onnx)
    spec, info = read_spec(int8_onnx)
    entry = refine_record(info, int8_onnx.name, spec.num_rotations)
    if entry is None or entry.cells is None:
        return None
    files = open_file_set(int8_onnx, info, spec, with_cells=True)
    graph, geo = files.cells, files.geometry
    opt, hi = batch_range(geo, entry.cells, spec.num_rotations)
    names = tuple(CellPlan(geo).input_names())
    rebuild = refine_command(int8_onnx.name, entry.default_k if k is None else k)
    return CellsEnginePlan(graph, engine_path(graph), opt, hi, names, rebuild)


def build_cells_engine_cli(plan: CellsEnginePlan) -> Tuple[Path, EngineInfo]:
    """The cells graph's fp32 engine (TF32 off): every input's batch axis 1 .. max blocks, tuned
    for opt."""
    from .runtime.trt.build import build_cells_engine

    return plan.engine_path, build_cells_engine(plan)
