"""Implicit INT8 calibration for TensorRT: 16-rotation batches and the calibration cache.

Two parts, so the logic is testable without TensorRT:

- :class:`CalibrationBatches`: a rewindable iterator over calibration heightmaps that yields the
  exact ``(K, 4, R, R)`` float32 batches the runtime's :class:`~edgeq.runtime.preprocess.Preprocessor`
  makes (one heightmap = one batch of its K rotations), in order, and restarts with ``reset()``;
- cache IO: :func:`read_cache` / :func:`write_cache`. The cache file holds the bytes TensorRT
  hands to ``write_calibration_cache``, written verbatim (atomically), so ``trtexec --int8
  --calib=FILE`` reads the same file;
- :func:`make_entropy_calibrator`: the thin ``trt.IInt8EntropyCalibrator2`` subclass, defined
  only when TensorRT imports, that copies each batch to the GPU (pycuda) in ``get_batch``.

Calibration caches depend on the GPU and TensorRT version: calibrate on the target device.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_write_bytes
from ..runtime.preprocess import Preprocessor

Heightmap = Tuple[np.ndarray, np.ndarray]  # (uint8 RGB (H,W,3), float metres (H,W))


class CalibrationBatches:
    """Preprocessed ``(K, 4, R, R)`` batches of calibration heightmaps, in order, rewindable.

    ``heightmaps`` is a sequence (``len`` + indexing, read again after ``reset``) of
    ``(color, depth)`` pairs; ``limit`` keeps the first N of them.
    """

    def __init__(self, heightmaps: Sequence[Heightmap], preprocessor: Preprocessor, limit: Optional[int] = None) -> None:
        if not hasattr(heightmaps, "__len__") or not hasattr(heightmaps, "__getitem__"):
            raise EdgeqError(
                f"calibration heightmaps must be a sequence (len + indexing, rewindable), got {type(heightmaps).__name__}"
            )
        if limit is not None and (not isinstance(limit, int) or limit < 1):
            raise EdgeqError(f"calibration image count {limit!r} is not accepted; expected a positive int")
        self.heightmaps = heightmaps
        self.preprocessor = preprocessor
        self.count = len(heightmaps) if limit is None else min(limit, len(heightmaps))
        if self.count < 1:
            raise EdgeqError("no calibration heightmaps: give a data folder with heightmaps (--calib-data)")
        self.position = 0
        self._buffer = np.empty(preprocessor.batch_shape, dtype=np.float32)

    @property
    def batch_shape(self) -> Tuple[int, int, int, int]:
        return self.preprocessor.batch_shape

    def __len__(self) -> int:
        return self.count

    def reset(self) -> None:
        """Start again from the first heightmap."""
        self.position = 0

    def next_batch(self) -> Optional[np.ndarray]:
        """The next batch (a reused C-contiguous buffer), or None when all were given."""
        if self.position >= self.count:
            return None
        color, depth = self.heightmaps[self.position]
        self.position += 1
        return self.preprocessor(color, depth, out=self._buffer)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Fresh copies of every batch from the start (for inspection and tests)."""
        self.reset()
        while True:
            b = self.next_batch()
            if b is None:
                return
            yield b.copy()


def read_cache(path: Optional[Union[str, Path]]) -> Optional[bytes]:
    """The calibration cache bytes at ``path``, or None when there is none (TensorRT then calibrates)."""
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        return None
    data = p.read_bytes()
    return data if data else None


def write_cache(path: Union[str, Path], data: Any) -> Path:
    """Write TensorRT's cache bytes verbatim (atomically); accepts bytes or a buffer (IHostMemory)."""
    raw = bytes(memoryview(data)) if not isinstance(data, bytes) else data
    if not raw:
        raise EdgeqError(f"TensorRT returned an empty calibration cache; nothing written to '{path}'")
    atomic_write_bytes(path, raw)
    return Path(path)


def make_entropy_calibrator(
    trt: Any, cuda: Any, batches: Optional[CalibrationBatches], cache_path: Optional[Union[str, Path]]
) -> Any:
    """A ``trt.IInt8EntropyCalibrator2`` over ``batches`` (None: cache only), caching at ``cache_path``.

    ``cuda`` is ``pycuda.driver`` with a current context. With a cache present and
    ``batches`` None, TensorRT reads the cache and never asks for a batch.
    """

    class EntropyCalibrator(trt.IInt8EntropyCalibrator2):  # type: ignore[misc, name-defined]
        def __init__(self) -> None:
            trt.IInt8EntropyCalibrator2.__init__(self)
            self.batches = batches
            self.cache_path = cache_path
            self.device_input = None
            self.batches_given = 0
            if batches is not None:
                batches.reset()
                self.device_input = cuda.mem_alloc(int(np.prod(batches.batch_shape)) * 4)

        def get_batch_size(self) -> int:
            # Explicit-batch networks carry the batch in the input shape; TensorRT wants 1 here.
            return 1

        def get_batch(self, names: List[str]) -> Optional[List[int]]:
            if self.batches is None:
                return None
            batch = self.batches.next_batch()
            if batch is None:
                return None
            cuda.memcpy_htod(self.device_input, batch)
            self.batches_given += 1
            return [int(self.device_input)]

        def read_calibration_cache(self) -> Optional[bytes]:
            return read_cache(self.cache_path)

        def write_calibration_cache(self, cache: Any) -> None:
            if self.cache_path is not None:
                write_cache(self.cache_path, cache)

        def free(self) -> None:
            if self.device_input is not None:
                self.device_input.free()
                self.device_input = None

    return EntropyCalibrator()
