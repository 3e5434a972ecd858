"""Implicit INT8 calibration for TensorRT: 16-rotation batches and the calibration cache.

The batches come from :class:`edgeq.runtime.calib_batches.CalibrationBatches` (the one rewindable
feeder every calibrator shares); what is TensorRT's here is testable without TensorRT:

- cache IO: :func:`read_cache` / :func:`write_cache`. The cache file holds the bytes TensorRT
  hands to ``write_calibration_cache``, written verbatim (atomically), so ``trtexec --int8
  --calib=FILE`` reads the same file;
- the cache's sidecar ``<cache>.json`` (sha256, TensorRT version, device, source ONNX): a cache
  that changed since, or was made elsewhere, is refused (:func:`check_cache`);
- :class:`Feeds`, the thin adapter to Polygraphy's data loader, and :func:`make_calibrator`:
  Polygraphy's entropy-v2 ``Calibrator`` fed with those batches (it copies each to the GPU itself).

Calibration caches depend on the GPU and TensorRT version: calibrate on the target device.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Union

import numpy as np

from ...errors import EdgeqError
from ...fileio import atomic_write_bytes, atomic_write_text, file_sha256
from ..calib_batches import CalibrationBatches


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
    hint = "recalibrate with calibration heightmaps (build-engine --data DIR), or delete the cache"
    if not side.is_file():
        raise EdgeqError(
            f"calibration cache '{cache_path.name}' has no sidecar '{side.name}', so where it was made "
            f"is unknown; {hint}"
        )
    try:
        facts = json.loads(side.read_text(encoding="utf-8"))
    except ValueError:
        facts = None
    if not isinstance(facts, dict) or facts.get("format") != CACHE_SIDECAR_FORMAT:
        raise EdgeqError(f"'{side.name}' is not an edgeq calibration-cache sidecar; {hint}")
    if facts.get("sha256") != file_sha256(cache_path):
        raise EdgeqError(
            f"calibration cache '{cache_path.name}' does not match its sidecar (sha256 differs: "
            f"it changed after edgeq wrote it); {hint}"
        )
    wrong = [
        f"{k} is {facts.get(k)!r}, here {v!r}"
        for k, v in expected.items()
        if v is not None and facts.get(k) != v
    ]
    if wrong:
        raise EdgeqError(
            f"calibration cache '{cache_path.name}' was made elsewhere ({'; '.join(wrong)}); {hint}"
        )
    return facts


class Feeds:
    """Polygraphy's calibration data loader: ``{input_name: batch}`` per heightmap, rewindable.

    Each batch is written into one reused C-contiguous buffer (Polygraphy copies it to the GPU
    before asking for the next)."""

    def __init__(self, batches: CalibrationBatches, input_name: str) -> None:
        self.batches = batches
        self.input_name = input_name
        self.given = 0
        self._buffer = np.empty(batches.batch_shape, dtype=np.float32)

    def __iter__(self) -> Iterator[Dict[str, np.ndarray]]:
        self.batches.reset()
        while True:
            batch = self.batches.next_batch(out=self._buffer)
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
