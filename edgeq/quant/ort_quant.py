"""ONNX Runtime's static quantizer fed with heightmaps: the data reader, activation ranges, QDQ output.

Kept apart from :mod:`edgeq.quant.calibrate` (the steps and the policy) so that the ORT-specific
calls are in one place: the rewindable data reader, ORT's calibrators called directly (so the
histogram size reaches them), ``quantize_static`` in QDQ format with a reusable ranges cache.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

from ..data import HeightmapSource
from ..errors import EdgeqError
from ..runtime.calibration import CalibrationBatches
from ..runtime.onnx_meta import INPUT_NAME
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec

METHODS = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy, "percentile": CalibrationMethod.Percentile}
CHUNK = 8  # heightmaps per calibrator pass: bounds the intermediate outputs kept in memory


class HeightmapCalibrationReader(CalibrationDataReader):
    """Rewindable ORT data reader: one ``(K, 4, R, R)`` batch per heightmap, as inference feeds it.

    A thin adapter (``get_next`` / ``rewind``) over the one feeder
    :class:`edgeq.runtime.calibration.CalibrationBatches`."""

    def __init__(
        self,
        source: HeightmapSource,
        indices: Sequence[int],
        spec: ModelSpec,
        input_name: str = INPUT_NAME,
        on_image: Optional[Callable[[int], None]] = None,
    ) -> None:
        self.batches = CalibrationBatches(source, Preprocessor(spec), indices=indices)
        self.spec = spec
        self.input_name = input_name
        self.on_image = on_image

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        batch = self.batches.next_batch()  # a fresh array each time: ORT may keep references
        if batch is None:
            return None
        if self.on_image is not None:
            self.on_image(1)
        return {self.input_name: batch}

    def rewind(self) -> None:
        self.batches.reset()

    def __len__(self) -> int:
        return len(self.batches)

    def set_range(self, start_index: int, end_index: int) -> None:
        self.batches.set_range(start_index, end_index)


def compute_ranges(pre: Path, reader: HeightmapCalibrationReader, options: Any, workdir: Path) -> Any:
    """Activation ranges (ORT ``TensorsData``) of every float tensor, fed in chunks of CHUNK heightmaps.

    Calls ORT's calibrators directly rather than through ``quantize_static``, which does not pass
    the histogram size on: its entropy calibrator then has as many bins as quantized levels (128)
    and can only return the min-max range. Here entropy uses TensorRT's 2048 bins into 128 levels,
    percentile 2048 bins at 99.999 %.
    """
    from onnxruntime.quantization import create_calibrator

    sym = options.act_type == "int8-sym"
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
    options: Any,
    excluded: Sequence[str],
    cache: Optional[Path] = None,
) -> None:
    """Calibrate (or reuse the ranges in ``cache``), then ``quantize_static`` in QDQ format."""
    from onnxruntime.quantization import save_tensors_data

    cache = cache or out.with_name(out.stem + ".ranges.json")
    if not cache.exists():  # computed in the work folder, then put in place atomically (edgeq.resume)
        from ..fileio import atomic_path

        fresh = out.with_name(out.stem + ".ranges.new.json")
        save_tensors_data(compute_ranges(pre, reader, options, out.parent), fresh)
        with atomic_path(cache) as tmp:
            tmp.write_bytes(fresh.read_bytes())
        fresh.unlink()
    sym = options.act_type == "int8-sym"
    with contextlib.redirect_stdout(io.StringIO()):
        quantize_static(
            str(pre),
            str(out),
            reader,
            quant_format=QuantFormat.QDQ,
            per_channel=options.per_channel,
            activation_type=QuantType.QInt8 if sym else QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            # 7-bit weights [-64, 64] (options.reduce_range): no u8 x s8 pair sum can pass int16 on
            # CPUs without VNNI (255 * 64 * 2 = 32640 <= 32767); see edgeq.runtime.cpu
            reduce_range=bool(getattr(options, "reduce_range", False)),
            nodes_to_exclude=list(excluded),
            calibrate_method=METHODS[options.method],
            extra_options={"ActivationSymmetric": sym, "WeightSymmetric": True},
            calibration_cache_path=str(cache),
        )


def check_runs(path: Path, spec: ModelSpec, input_name: str) -> None:
    """The quantized model loads in ONNX Runtime and returns the K coarse maps of one decision batch."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    k = spec.num_rotations
    x = np.zeros((k, 4, spec.input_size, spec.input_size), dtype=np.float32)
    y = sess.run(None, {input_name: x})[0]
    if y.shape != (k, 2, spec.output_size, spec.output_size) or not np.isfinite(y).all():
        raise EdgeqError(f"quantized model returns {y.shape} (finite: {bool(np.isfinite(y).all())}); expected ({k}, 2, {spec.output_size}, {spec.output_size})")
