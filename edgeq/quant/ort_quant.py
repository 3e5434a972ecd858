"""ONNX Runtime's static quantizer fed with heightmaps: the data reader, activation ranges, QDQ output.

Kept apart from :mod:`edgeq.quant.ptq` (the steps and the policy) so that the ORT-specific
calls are in one place: the rewindable data reader, ORT's calibrators called directly (so the
histogram size reaches them), ``quantize_static`` in QDQ format with a reusable ranges cache.
"""

from __future__ import annotations

import contextlib
import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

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
from ..runtime.calib_batches import CalibrationBatches
from ..runtime.onnx_meta import INPUT_NAME
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec

METHODS = {
    "minmax": CalibrationMethod.MinMax,
    "entropy": CalibrationMethod.Entropy,
    "percentile": CalibrationMethod.Percentile,
}
CHUNK = 8  # batches per calibrator pass: bounds the intermediate outputs kept in memory
_log = logging.getLogger("edgeq")


def calibration_rotations(position: int, rotations: int, k: int) -> List[int]:
    """The ``rotations`` of the ``k`` a calibration heightmap at ``position`` contributes: evenly
    spaced, the offset moving with the position, so consecutive heightmaps cover all ``k``."""
    if rotations >= k:
        return list(range(k))
    step = k // rotations
    return [(position % step + j * step) % k for j in range(rotations)]


class HeightmapCalibrationReader(CalibrationDataReader):
    """Rewindable ORT data reader over the one feeder :class:`edgeq.runtime.calib_batches.CalibrationBatches`
    (``get_next`` / ``rewind``): the ``(K, 4, R, R)`` batch inference feeds for each heightmap,
    or, with ``rotations`` < K, :func:`calibration_rotations` of each heightmap, those of
    ``K // rotations`` heightmaps packed into one batch of at most K rows (the 16 rotations of one
    heightmap are strongly correlated; fewer per heightmap cut the calibration pass, measured in
    docs/quantization.md)."""

    def __init__(
        self,
        source: HeightmapSource,
        indices: Sequence[int],
        spec: ModelSpec,
        input_name: str = INPUT_NAME,
        on_image: Optional[Callable[[int], None]] = None,
        rotations: Optional[int] = None,
    ) -> None:
        self.batches = CalibrationBatches(source, Preprocessor(spec), indices=indices)
        self.spec = spec
        self.input_name = input_name
        self.on_image = on_image
        k = spec.num_rotations
        if rotations is not None and (
            isinstance(rotations, bool) or not isinstance(rotations, int) or not 1 <= rotations
        ):
            raise EdgeqError(
                f"calibration rotations per heightmap {rotations!r} must be a whole number 1 .. {k}"
            )
        self.rotations = k if rotations is None else min(int(rotations), k)
        #: heightmaps packed into one batch
        self.per_batch = 1 if self.rotations >= k else max(1, k // self.rotations)

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        k = self.spec.num_rotations
        if self.rotations >= k:
            batch = self.batches.next_batch()  # a fresh array each time: ORT may keep references
            if batch is None:
                return None
            if self.on_image is not None:
                self.on_image(1)
            return {self.input_name: batch}
        parts: List[np.ndarray] = []
        for _ in range(self.per_batch):
            position = self.batches.position
            batch = self.batches.next_batch()
            if batch is None:
                break
            parts.append(batch[calibration_rotations(position, self.rotations, k)])
            if self.on_image is not None:
                self.on_image(1)
        if not parts:
            return None
        return {self.input_name: np.ascontiguousarray(np.concatenate(parts))}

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
        pre,
        [],
        augmented_model_path=str(workdir / "augmented.onnx"),
        calibrate_method=METHODS[options.method],
        extra_options=extra,
    )
    if options.method == "percentile" and sym:  # ORT's histogram of |x|, without its sort per chunk
        from .histogram import FastAbsHistogramCollector

        calibrator.collector = FastAbsHistogramCollector(
            method="percentile",
            symmetric=True,
            num_bins=2048,
            num_quantized_bins=128,
            percentile=99.999,
            scenario="same",
        )
    with contextlib.redirect_stdout(io.StringIO()):  # ORT's histogram chatter
        for start, end in chunk_ranges(len(reader), reader.per_batch):
            reader.set_range(start, end)
            calibrator.collect_data(reader)
        return calibrator.compute_data()


def chunk_ranges(n: int, per_batch: int = 1) -> List[Tuple[int, int]]:
    """Heightmap ranges of one calibrator pass each: CHUNK batches of ``per_batch`` heightmaps,
    then the heightmaps left over (a smaller batch) on their own, so the batches of one pass
    have one shape (ORT stacks them)."""
    full = (n // per_batch) * per_batch
    step = CHUNK * per_batch
    ranges = [(s, min(s + step, full)) for s in range(0, full, step)]
    return ranges + ([(full, n)] if full < n else [])


@dataclass(frozen=True)
class QdqJob:
    """One QDQ quantization: the preprocessed model ``pre`` -> ``out`` under ``options``
    (:class:`edgeq.quant.ptq.CalibrationOptions`), the ``excluded`` nodes kept in float, the
    activation ranges ``cache`` (None: beside ``out``) and ``keep``, where an earlier run's ranges
    are kept for later runs (None: not kept)."""

    pre: Path
    out: Path
    options: Any
    excluded: Tuple[str, ...] = ()
    cache: Optional[Path] = None
    keep: Optional[Path] = None


def quantize_qdq(job: QdqJob, reader: HeightmapCalibrationReader) -> None:
    """Calibrate on ``reader`` (or reuse the ranges in ``job.cache``, or those kept at ``job.keep``
    by an earlier run when they pass :func:`kept_ranges_ok`), then ``quantize_static`` in QDQ
    format; fresh ranges are also kept at ``job.keep``."""
    from onnxruntime.quantization import save_tensors_data

    from ..fileio import atomic_path

    pre, out, options, keep = job.pre, job.out, job.options, job.keep
    cache = job.cache or out.with_name(out.stem + ".ranges.json")
    if not cache.exists() and keep is not None and kept_ranges_ok(keep, pre):  # computed by an earlier run
        with atomic_path(cache) as tmp:
            tmp.write_bytes(keep.read_bytes())
    if not cache.exists():  # computed in the work folder, then put in place atomically (edgeq.ranges_cache)
        fresh = out.with_name(out.stem + ".ranges.new.json")
        save_tensors_data(compute_ranges(pre, reader, options, out.parent), fresh)
        with atomic_path(cache) as tmp:
            tmp.write_bytes(fresh.read_bytes())
        if keep is not None:
            try:
                keep.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(keep) as tmp:
                    tmp.write_bytes(fresh.read_bytes())
            except OSError as e:  # the file does not need the kept copy
                _log.warning(
                    f"note: the activation ranges were not kept at '{keep}' ({type(e).__name__}: {e})"
                )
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
            nodes_to_exclude=list(job.excluded),
            calibrate_method=METHODS[options.method],
            extra_options={"ActivationSymmetric": sym, "WeightSymmetric": True},
            calibration_cache_path=str(cache),
        )


def kept_ranges_ok(path: Path, pre: Path) -> bool:
    """Whether ``path`` holds activation ranges ORT can use for ``pre``: JSON within bounds, a
    ranges record whose tensors are ``pre``'s, each with finite lowest <= highest. A file that is
    not is a one-line note on the ``edgeq`` logger (the ranges are computed again, replacing it)."""
    import onnx
    from onnxruntime.quantization.calibrate import TensorsData

    from ..runtime.bounds import json_text

    if not path.is_file():
        return False
    try:
        data = json_text(path.read_text(encoding="utf-8"), f"kept activation ranges '{path}'")
        ranges = TensorsData.from_dict(data)
        proto = onnx.load(str(pre), load_external_data=False)
        names = {v.name for v in proto.graph.value_info} | {i.name for i in proto.graph.input}
        names |= {o.name for o in proto.graph.output} | {o for n in proto.graph.node for o in n.output}
        if not ranges.keys() or not set(ranges.keys()) <= names:
            raise EdgeqError(f"kept activation ranges '{path}' name tensors the model does not have")
        for name, td in ranges.items():
            lo, hi = (float(np.asarray(v).reshape(-1)[0]) for v in td.range_value)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise EdgeqError(f"kept activation ranges '{path}': tensor {name!r} has range ({lo}, {hi})")
    except EdgeqError as e:
        _log.warning(f"note: {e}; computing the ranges again")
        return False
    except (OSError, ValueError, TypeError, KeyError, AttributeError, IndexError, UnicodeDecodeError) as e:
        first = str(e).splitlines()[0] if str(e) else "no details"
        _log.warning(
            f"note: kept activation ranges '{path}' are not readable ({type(e).__name__}: {first[:200]}); "
            "computing the ranges again"
        )
        return False
    return True


def check_runs(path: Path, spec: ModelSpec, input_name: str) -> None:
    """The quantized model loads in ONNX Runtime and returns the K coarse maps of one decision batch."""
    import onnxruntime as ort

    from ..runtime.onnx_meta import model_source

    sess = ort.InferenceSession(model_source(path), providers=["CPUExecutionProvider"])
    k = spec.num_rotations
    x = np.zeros((k, 4, spec.input_size, spec.input_size), dtype=np.float32)
    y = sess.run(None, {input_name: x})[0]
    if y.shape != (k, 2, spec.output_size, spec.output_size) or not np.isfinite(y).all():
        raise EdgeqError(
            f"quantized model returns {y.shape} (finite: {bool(np.isfinite(y).all())}); expected ({k}, 2, "
            f"{spec.output_size}, {spec.output_size})"
        )
