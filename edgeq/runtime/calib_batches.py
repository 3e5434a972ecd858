"""The one rewindable feeder of calibration batches, shared by every INT8 calibrator.

A calibrator (ONNX Runtime's static quantizer, TensorRT's entropy calibrator through
Polygraphy, torch2trt's ``int8_calib_dataset``) sees exactly what inference sees: the
``(K, 4, R, R)`` float32 batch the runtime's :class:`~edgeq.runtime.preprocess.Preprocessor`
makes of one heightmap (one heightmap = one batch of its K rotations). :class:`CalibrationBatches`
holds that rule once: random access (:meth:`~CalibrationBatches.batch`), a cursor over a range
(:meth:`~CalibrationBatches.next_batch`, :meth:`~CalibrationBatches.set_range`) and
:meth:`~CalibrationBatches.reset` to start again, because calibrators read their data more than
once. Each library gets a thin adapter over it: ``edgeq.quant.ort_quant.HeightmapCalibrationReader``
(``get_next`` / ``rewind``), ``edgeq.runtime.trt.calibrator.Feeds`` (Polygraphy's data loader) and
``edgeq.export.torch2trt.TorchCalibrationDataset`` (``len`` + indexing, torch tensors).
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from typing import Iterator, Optional, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError
from .preprocess import Preprocessor

Heightmap = Tuple[np.ndarray, np.ndarray]  # (uint8 RGB (H,W,3), float metres (H,W))


class CalibrationBatches:
    """Preprocessed ``(K, 4, R, R)`` batches of calibration heightmaps, in order, rewindable.

    ``heightmaps`` is a sequence (``len`` + indexing, read again after ``reset``) of
    ``(color, depth)`` pairs, e.g. an :class:`edgeq.data.HeightmapSource`; a source with a
    ``check(index, size)`` method is read through it, so a heightmap of the wrong size is refused
    with its file's name. ``indices`` picks and orders items of ``heightmaps`` (default: all, in
    order); ``limit`` keeps the first N of those.
    """

    def __init__(
        self,
        heightmaps: Sequence[Heightmap],
        preprocessor: Preprocessor,
        limit: Optional[int] = None,
        indices: Optional[Sequence[int]] = None,
    ) -> None:
        if not hasattr(heightmaps, "__len__") or not hasattr(heightmaps, "__getitem__"):
            raise EdgeqError(
                "calibration heightmaps must be a sequence (len + indexing, rewindable), got "
                f"{type(heightmaps).__name__}"
            )
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
            raise EdgeqError(f"calibration image count {limit!r} is not accepted; expected a positive int")
        self.heightmaps = heightmaps
        self.preprocessor = preprocessor
        chosen = list(range(len(heightmaps))) if indices is None else [int(i) for i in indices]
        self.indices = chosen if limit is None else chosen[:limit]
        if not self.indices:
            raise EdgeqError("no calibration heightmaps: give calibration data that holds heightmaps")
        self.set_range(0, len(self.indices))

    @property
    def batch_shape(self) -> Tuple[int, int, int, int]:
        return self.preprocessor.batch_shape

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def count(self) -> int:
        """How many heightmaps (batches) this feeder gives."""
        return len(self.indices)

    def heightmap(self, position: int) -> Heightmap:
        """The heightmap at ``position`` (0 .. len-1), checked against the model's heightmap size."""
        if not 0 <= position < len(self.indices):
            raise IndexError(position)
        item = self.indices[position]
        check = getattr(self.heightmaps, "check", None)
        if check is not None:
            return check(item, self.preprocessor.spec.heightmap_size)
        return self.heightmaps[item]

    def batch(self, position: int, out: Optional[np.ndarray] = None) -> np.ndarray:
        """The batch of heightmap ``position``; a fresh array unless ``out`` (C-contiguous) is given."""
        color, depth = self.heightmap(position)
        return self.preprocessor(color, depth, out=out)

    # -- the cursor ------------------------------------------------------------------------
    def set_range(self, start: int, end: int) -> None:
        """Give positions ``start .. end-1`` from now on (ONNX Runtime calibrates in chunks)."""
        self.start, self.end = int(start), min(int(end), len(self.indices))
        self.position = self.start

    def reset(self) -> None:
        """Start again from the first position of the range."""
        self.position = self.start

    def next_batch(self, out: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
        """The next batch (into ``out`` when given), or None when the range is exhausted."""
        if self.position >= self.end:
            return None
        position = self.position
        self.position += 1
        return self.batch(position, out)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Fresh copies of every batch of the range from its start (for inspection and tests)."""
        self.reset()
        while True:
            b = self.next_batch()
            if b is None:
                return
            yield b
