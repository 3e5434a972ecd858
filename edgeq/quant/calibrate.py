"""INT8 post-training quantization of an exported model with ONNX Runtime (QDQ format).

:func:`calibrate` draws ``images`` heightmaps at random (seeded) from a
:class:`~edgeq.data.HeightmapSource`, turns each into its K rotated inputs with the same
:class:`~edgeq.runtime.preprocess.Preprocessor` inference uses, and feeds those batches to
``onnxruntime.quantization.quantize_static`` after ORT's ``quant_pre_process``. Held-out heightmaps
(never used for calibration) then measure decision fidelity against the fp32 model.

Defaults were chosen by measured decision fidelity (docs/quantization.md): percentile
(99.999 %) activation ranges (76 % top-1 agreement against 64 % for min-max; ORT's entropy
clipped the input and broke decisions), per-channel weights, the final 1x1 head kept in float
(never worse, and it keeps the Q maxima the argmax depends on), activations signed int8 with
zero point 0: what TensorRT's explicit quantization requires, so the same file serves ORT on a
CPU and TensorRT on the Jetson (``uint8`` measured a little better on ORT/x86 but TensorRT
refuses it).
Calibration is fed in chunks of CHUNK heightmaps so memory stays flat for 1000 images.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from .. import __version__
from ..data import HeightmapSource, Subset, SynthSource, open_source
from ..errors import EdgeqError, choice_error
from ..fileio import atomic_path, file_sha256, library_call, working_folder
from ..progress import progress_bar
from ..runtime.digest import seal
from ..runtime.onnx_meta import INPUT_NAME, metadata_props, read_spec
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec

METHODS = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy, "percentile": CalibrationMethod.Percentile}
ACTIVATIONS = ("int8-sym", "uint8")
CHUNK = 8  # heightmaps per calibrator pass: bounds the intermediate outputs kept in memory


@dataclass(frozen=True)
class CalibrationOptions:
    """What :func:`calibrate` does; the defaults are the measured best (docs/quantization.md)."""

    images: int = 1000  # heightmaps drawn for calibration (the paper: 1000)
    method: str = "percentile"  # activation range method: minmax | entropy | percentile
    per_channel: bool = True  # one weight scale per output channel
    quantize_head: bool = False  # also quantize the final 1x1 conv(s) producing Q
    activations: str = "int8-sym"  # int8-sym: signed, zero point 0 (TensorRT) | uint8: asymmetric
    seed: int = 0  # seed of the random draw (and of the synthetic set when no data is given)
    heldout: int = 100  # held-out heightmaps for the fidelity report; 0 skips it

    def check(self) -> None:
        if self.method not in METHODS:
            raise choice_error("calibration method", self.method, METHODS)
        if self.activations not in ACTIVATIONS:
            raise choice_error("activation type", self.activations, ACTIVATIONS)
        if not isinstance(self.images, int) or self.images < 1:
            raise EdgeqError(f"--images {self.images!r} must be a whole number >= 1")
        if self.heldout < 0:
            raise EdgeqError(f"--heldout {self.heldout} must be >= 0")


@dataclass
class CalibrationResult:
    path: Path
    spec: ModelSpec
    info: Dict[str, Any]
    seconds: float
    fidelity: Optional[Any] = None  # edgeq.quant.fidelity.FidelityReport
    note: str = ""

    def describe(self) -> str:
        c = self.info["calibration"]
        lines = [
            f"wrote {self.path} (int8-qdq, {self.path.stat().st_size / 1e6:.1f} MB, {self.seconds:.1f} s)",
            f"calibration: {c['images']} heightmaps from {c['data']}, seed {c['seed']}, method {c['method']}, "
            f"per-channel {'on' if c['per_channel'] else 'off'}, activations {c['activations']}, "
            f"float nodes {c['excluded_nodes'] or 'none'}",
            f"QDQ: {c['quantize_nodes']} QuantizeLinear, {c['dequantize_nodes']} DequantizeLinear",
        ]
        if self.fidelity is not None:
            lines.append(self.fidelity.describe())
        if self.note:
            lines.append(self.note)
        return "\n".join(lines)


class HeightmapCalibrationReader(CalibrationDataReader):
    """Rewindable ORT data reader: one ``(K, 4, R, R)`` batch per heightmap, as inference feeds it."""

    def __init__(
        self,
        source: HeightmapSource,
        indices: Sequence[int],
        spec: ModelSpec,
        input_name: str = INPUT_NAME,
        on_image: Optional[Callable[[int], None]] = None,
    ) -> None:
        self.source = source
        self.indices = [int(i) for i in indices]
        self.spec = spec
        self.pre = Preprocessor(spec)
        self.input_name = input_name
        self.on_image = on_image
        self.set_range(0, len(self.indices))

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        if self.pos >= self.end:
            return None
        color, depth = self.source.check(self.indices[self.pos], self.spec.heightmap_size)
        self.pos += 1
        batch = self.pre(color, depth)  # a fresh array each time: ORT may keep references
        if self.on_image is not None:
            self.on_image(1)
        return {self.input_name: batch}

    def rewind(self) -> None:
        self.pos = self.start

    def __len__(self) -> int:
        return len(self.indices)

    def set_range(self, start_index: int, end_index: int) -> None:
        self.start, self.end = int(start_index), min(int(end_index), len(self.indices))
        self.pos = self.start


def default_output(model: Union[str, Path]) -> Path:
    """``<model stem>.int8.onnx`` beside the input."""
    model = Path(model)
    return model.with_name(model.stem + ".int8.onnx")


def resolve_source(data: Union[None, str, Path, HeightmapSource], spec: ModelSpec, count: int, seed: int) -> HeightmapSource:
    """The given source, the folder's source, or (None) ``count`` synthetic tabletops of ``seed``."""
    if isinstance(data, HeightmapSource):
        return data
    if data is None:
        return SynthSource(count, seed, spec.heightmap_size, spec.resolution, spec.workspace)
    return open_source(data)


def head_nodes(proto: onnx.ModelProto) -> List[str]:
    """Names of the nodes computing Q: the convs that feed the graph output (through Concat etc.)."""
    producer = {o: n for n in proto.graph.node for o in n.output}
    heads: List[str] = []
    todo = [o.name for o in proto.graph.output]
    while todo:
        node = producer.get(todo.pop())
        if node is None:
            continue
        if node.op_type in ("Conv", "Gemm", "MatMul", "ConvTranspose"):
            heads.append(node.name)
        elif node.op_type in ("Concat", "Identity", "Reshape", "Transpose", "Squeeze", "Unsqueeze", "Flatten"):
            todo.extend(i for i in node.input if i in producer)
    return sorted(heads)


def validate_items(source: HeightmapSource, indices: Sequence[int], spec: ModelSpec, progress: bool) -> None:
    """Read every chosen heightmap once, so a bad file fails before minutes of calibration."""
    if isinstance(source, SynthSource) or (isinstance(source, Subset) and isinstance(source.source, SynthSource)):
        return
    with progress_bar("checking heightmaps", len(indices), progress) as advance:
        for i in indices:
            source.check(i, spec.heightmap_size)
            advance(1)


def calibrate(
    model: Union[str, Path],
    data: Union[None, str, Path, HeightmapSource] = None,
    options: CalibrationOptions = CalibrationOptions(),
    output: Optional[Union[str, Path]] = None,
    progress: bool = False,
) -> CalibrationResult:
    """Quantize the fp32 edgeq ONNX ``model`` to INT8 QDQ; see the module docstring."""
    t0 = time.perf_counter()
    options.check()
    model = Path(model)
    spec, info = read_spec(model)
    if info.get("precision", "fp32") != "fp32":
        raise EdgeqError(f"'{model}' is already {info.get('precision')}; calibrate the fp32 export")
    output = Path(output) if output is not None else default_output(model)
    if output.suffix != ".onnx":
        raise EdgeqError(f"output '{output}' must end in .onnx")
    if output.resolve() == model.resolve():
        raise EdgeqError(f"output '{output}' would overwrite the input model; choose another path")
    source = resolve_source(data, spec, options.images + options.heldout, options.seed)
    calib_idx, held_idx = source.split(options.images, options.heldout, options.seed)
    validate_items(source, calib_idx + held_idx, spec, progress)
    input_name = info.get("input_name", INPUT_NAME)

    with tempfile.TemporaryDirectory(prefix="edgeq-calib-") as tmpdir:
        pre = Path(tmpdir) / "pre.onnx"
        src = str(model.resolve())
        with contextlib.redirect_stdout(io.StringIO()), working_folder(tmpdir):  # ORT may drop files in the cwd
            library_call("ONNX Runtime's shape inference", quant_pre_process, src, str(pre))
        pre_proto = onnx.load(str(pre))
        excluded = [] if options.quantize_head else head_nodes(pre_proto)
        qdq = Path(tmpdir) / "qdq.onnx"
        with progress_bar(f"calibrating ({options.method})", len(calib_idx), progress) as advance:
            reader = HeightmapCalibrationReader(source, calib_idx, spec, input_name, advance)
            quantize_qdq(pre, qdq, reader, options, excluded)
        proto = onnx.load(str(qdq))
    ops = [n.op_type for n in proto.graph.node]
    n_q, n_dq = ops.count("QuantizeLinear"), ops.count("DequantizeLinear")
    if n_q == 0 or n_dq == 0:
        raise EdgeqError(f"ONNX Runtime inserted no QuantizeLinear/DequantizeLinear nodes into '{model}'")
    new_info = dict(info)
    new_info.update(precision="int8-qdq", edgeq_version=__version__)
    new_info["calibration"] = {
        "method": options.method,
        "images": len(calib_idx),
        "seed": options.seed,
        "per_channel": options.per_channel,
        "activations": options.activations,
        "weights": "int8-sym",
        "data": source.description,
        "excluded_nodes": excluded,
        "heldout": len(held_idx),
        "quantize_nodes": n_q,
        "dequantize_nodes": n_dq,
        "onnxruntime": _ort_version(),
        "fp32_sha256": file_sha256(model),
    }
    del proto.metadata_props[:]
    for key, value in metadata_props(spec, new_info).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    seal(proto)
    with atomic_path(output) as tmp:  # renamed into place only after the fidelity report
        onnx.save(proto, str(tmp))
        _check_runs(tmp, spec, input_name)
        result = CalibrationResult(output, spec, new_info, 0.0)
        if held_idx:
            from .fidelity import compare

            report = compare(model, tmp, Subset(source, held_idx), len(held_idx), options.seed, progress=progress)
            result.fidelity = replace(report, b=str(output))
        elif options.heldout:
            result.note = f"fidelity skipped: all {len(source)} heightmaps of {source.description} went into calibration"
    result.seconds = time.perf_counter() - t0
    return result


def compute_ranges(pre: Path, reader: HeightmapCalibrationReader, options: CalibrationOptions, workdir: Path) -> Any:
    """Activation ranges (ORT ``TensorsData``) of every float tensor, fed in chunks of CHUNK heightmaps.

    Calls ORT's calibrators directly rather than through ``quantize_static``, which does not pass
    the histogram size on: its entropy calibrator then has as many bins as quantized levels (128)
    and can only return the min-max range. Here entropy uses TensorRT's 2048 bins into 128 levels,
    percentile 2048 bins at 99.999 %.
    """
    from onnxruntime.quantization import create_calibrator

    sym = options.activations == "int8-sym"
    extra: Dict[str, Any] = {"symmetric": sym}
    if options.method == "entropy":
        extra.update(num_bins=2048, num_quantized_bins=128)
    elif options.method == "percentile":
        extra.update(num_bins=2048, percentile=99.999)
    calibrator = create_calibrator(
        pre, [], augmented_model_path=str(workdir / "augmented.onnx"),
        calibrate_method=METHODS[options.method], extra_options=extra,
    )
    n = len(reader)
    with contextlib.redirect_stdout(io.StringIO()):  # ORT's histogram chatter
        for start in range(0, n, CHUNK):
            reader.set_range(start, start + CHUNK)
            calibrator.collect_data(reader)
        return calibrator.compute_data()


def quantize_qdq(
    pre: Path,
    out: Path,
    reader: HeightmapCalibrationReader,
    options: CalibrationOptions,
    excluded: Sequence[str],
    cache: Optional[Path] = None,
) -> None:
    """Calibrate (or reuse the ranges in ``cache``), then ``quantize_static`` in QDQ format."""
    from onnxruntime.quantization import save_tensors_data

    cache = cache or out.with_name(out.stem + ".ranges.json")
    if not cache.exists():
        save_tensors_data(compute_ranges(pre, reader, options, out.parent), cache)
    sym = options.activations == "int8-sym"
    with contextlib.redirect_stdout(io.StringIO()):
        quantize_static(
            str(pre),
            str(out),
            reader,
            quant_format=QuantFormat.QDQ,
            per_channel=options.per_channel,
            activation_type=QuantType.QInt8 if sym else QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=list(excluded),
            calibrate_method=METHODS[options.method],
            extra_options={"ActivationSymmetric": sym, "WeightSymmetric": True},
            calibration_cache_path=str(cache),
        )


def _check_runs(path: Path, spec: ModelSpec, input_name: str) -> None:
    """The quantized model loads in ONNX Runtime and returns the K coarse maps."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.zeros((spec.num_rotations, 4, spec.input_size, spec.input_size), dtype=np.float32)  # the decision batch
    y = sess.run(None, {input_name: x})[0]
    if y.shape != (spec.num_rotations, 2, spec.output_size, spec.output_size) or not np.isfinite(y).all():
        raise EdgeqError(f"quantized model returns {y.shape} (finite: {bool(np.isfinite(y).all())}); expected ({spec.num_rotations}, 2, {spec.output_size}, {spec.output_size})")


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def result_dict(result: CalibrationResult) -> Dict[str, Any]:
    d: Dict[str, Any] = {"path": str(result.path), "seconds": result.seconds, "info": result.info}
    if result.fidelity is not None:
        d["fidelity"] = asdict(result.fidelity)
    return json.loads(json.dumps(d))
