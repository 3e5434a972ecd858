"""Implicit INT8 calibration for TensorRT: 16-rotation batches and the calibration cache.

Two parts, so the logic is testable without TensorRT:

- :class:`CalibrationBatches`: a rewindable iterator over calibration heightmaps that yields the
  exact ``(K, 4, R, R)`` float32 batches the runtime's :class:`~edgeq.runtime.preprocess.Preprocessor`
  makes (one heightmap = one batch of its K rotations), in order, and restarts with ``reset()``;
- cache IO: :func:`read_cache` / :func:`write_cache`. The cache file holds the bytes TensorRT
  hands to ``write_calibration_cache``, written verbatim (atomically), so ``trtexec --int8
  --calib=FILE`` reads the same file;
- the cache's sidecar ``<cache>.json`` (sha256, TensorRT version, device, source ONNX): a cache
  that changed since, or was made elsewhere, is refused (:func:`check_cache`);
- :func:`make_calibrator`: Polygraphy's entropy-v2 ``Calibrator`` fed with those batches (it
  copies each to the GPU itself).

Calibration caches depend on the GPU and TensorRT version: calibrate on the target device.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_write_bytes, atomic_write_text, file_sha256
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


CACHE_SIDECAR_FORMAT = "edgeq-trt-calibration"


def cache_sidecar_path(cache_path: Union[str, Path]) -> Path:
    """``model.calib`` -> ``model.calib.json`` (where and from what the cache was made)."""
    p = Path(cache_path)
    return p.with_name(p.name + ".json")


def write_cache_facts(cache_path: Union[str, Path], facts: Dict[str, Any]) -> Dict[str, Any]:
    """Write the cache's sidecar: its sha256 plus ``facts`` (TensorRT, device, ONNX, images)."""
    full = dict(facts, format=CACHE_SIDECAR_FORMAT, sha256=file_sha256(cache_path))
    atomic_write_text(cache_sidecar_path(cache_path), json.dumps(full, indent=2, sort_keys=True) + "\n")
    return full


def check_cache(cache_path: Union[str, Path], **expected: Any) -> Dict[str, Any]:
    """Refuse, in one line, a cache without a sidecar, changed since (sha256), or made elsewhere.

    ``expected`` holds the facts that must match (``trt_version``, ``device_name``,
    ``source_onnx_sha256``, ...). Returns the sidecar's facts.
    """
    cache_path = Path(cache_path)
    side = cache_sidecar_path(cache_path)
    hint = "recalibrate with --calib-data DIR (or delete the cache)"
    if not side.is_file():
        raise EdgeqError(f"calibration cache '{cache_path.name}' has no sidecar '{side.name}', so where it was made is unknown; {hint}")
    try:
        facts = json.loads(side.read_text(encoding="utf-8"))
    except ValueError:
        facts = None
    if not isinstance(facts, dict) or facts.get("format") != CACHE_SIDECAR_FORMAT:
        raise EdgeqError(f"'{side.name}' is not an edgeq calibration-cache sidecar; {hint}")
    if facts.get("sha256") != file_sha256(cache_path):
        raise EdgeqError(f"calibration cache '{cache_path.name}' does not match its sidecar (sha256 differs: "
                         f"it changed after edgeq wrote it); {hint}")
    wrong = [f"{k} is {facts.get(k)!r}, here {v!r}" for k, v in expected.items() if v is not None and facts.get(k) != v]
    if wrong:
        raise EdgeqError(f"calibration cache '{cache_path.name}' was made elsewhere ({'; '.join(wrong)}); {hint}")
    return facts


class Feeds:
    """Polygraphy's calibration data loader: ``{input_name: batch}`` per heightmap, rewindable."""

    def __init__(self, batches: CalibrationBatches, input_name: str) -> None:
        self.batches = batches
        self.input_name = input_name
        self.given = 0

    def __iter__(self) -> Iterator[Dict[str, np.ndarray]]:
        self.batches.reset()
        while True:
            batch = self.batches.next_batch()
            if batch is None:
                return
            self.given += 1
            yield {self.input_name: batch}


def make_calibrator(batches: Optional[CalibrationBatches], input_name: str, cache_file: Path) -> Any:
    """Polygraphy's entropy-v2 ``Calibrator`` over ``batches`` (None: the cache in ``cache_file`` only).

    ``cache_file`` is a scratch file Polygraphy reads and writes (non-atomically); the caller
    copies its bytes verbatim to the real cache afterwards (:func:`write_cache`).
    """
    from polygraphy.backend.trt import Calibrator

    feeds: Any = Feeds(batches, input_name) if batches is not None else []
    return Calibrator(feeds, cache=str(cache_file))
