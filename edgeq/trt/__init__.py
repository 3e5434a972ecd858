"""TensorRT support: engine building (on Polygraphy), implicit-INT8 calibration, build-fact sidecars.

Everything imports without TensorRT or Polygraphy; the functions that need them raise
:class:`~edgeq.errors.MissingDependency` naming ``pip install 'edgeq[tensorrt]'`` (on a Jetson,
TensorRT itself comes from JetPack: see ``runtimes/jetson-xavier-nx/``). Python 3.8 compatible.
"""

from __future__ import annotations

from ..runtime.trt.engine_info import (
    EngineInfo,
    check_engine,
    mismatches,
    read_engine_info,
    sidecar_path,
    write_engine_info,
)
from .calibrator import CalibrationBatches, read_cache, write_cache

__all__ = [
    "CalibrationBatches",
    "EngineInfo",
    "check_engine",
    "mismatches",
    "read_cache",
    "read_engine_info",
    "sidecar_path",
    "write_cache",
    "write_engine_info",
]
