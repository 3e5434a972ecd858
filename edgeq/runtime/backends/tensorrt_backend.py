"""TensorRT backends ``trt-fp16`` and ``trt-int8`` (NVIDIA GPUs, Jetson). Torch-free, Py 3.8.

A backend loads either

- an engine ``X.engine`` built by ``edgeq build-engine`` (its sidecar ``X.engine.json`` gives
  the spec and is checked against this TensorRT and GPU: a mismatch is refused, not crashed), or
- an edgeq ``X.onnx``: the engine is built on first use into ``X.trt-fp16.engine`` /
  ``X.trt-int8.engine`` beside it and reused while its sidecar still matches (same ONNX hash,
  TensorRT, GPU). ``trt-int8`` on a QDQ ONNX builds explicit INT8; on an fp32 ONNX it needs the
  calibration cache ``X.trt-int8.calib`` (made by ``edgeq build-engine --precision int8``).

Options (``Runtime(..., **options)``): ``dla_core`` (int, builds only), ``device`` (CUDA index),
``calib_cache`` (path), ``rebuild`` (bool: ignore a cached engine).

Both work through the generic backend interface (``infer(batch)`` on the decision batch), so
everything built on :func:`edgeq.runtime.backends.create` (``Runtime``, ``edgeq bench``,
``edgeq compare --backend-b trt-int8``) runs them unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, MissingDependency
from ..spec import ModelSpec
from ..trt.engine_info import mismatches, read_engine_info
from .base import Backend


def _require_tensorrt(name: str) -> None:
    """MissingDependency (install hint of the backend table) when TensorRT is absent; one-line
    EdgeqError when it is broken or of an unsupported version."""
    from ..trt import compat

    try:
        compat.import_tensorrt(f"backend '{name}'")
    except MissingDependency:
        from . import backend_info, missing

        raise missing(backend_info(name)) from None


def probe() -> Optional[str]:
    """Why the trt-* backends cannot start here (TensorRT, its version, polygraphy, a CUDA device), or
    None."""
    from ..trt import compat

    try:
        compat.import_tensorrt()
        compat.CudaDevice(0)
    except EdgeqError as e:  # MissingDependency included
        return str(e)
    return None


class TensorRTBackend(Backend):
    """A TensorRT engine for one decision batch ``(K, 4, R, R)``."""

    OPTIONS: Tuple[str, ...] = ("device", "dla_core", "calib_cache", "rebuild")

    probe = staticmethod(probe)

    name = "trt-fp16"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        options = self.options
        if self.name not in ("trt-fp16", "trt-int8"):
            raise EdgeqError(f"TensorRTBackend serves trt-fp16 and trt-int8, not '{self.name}'")
        self.precision = self.name[len("trt-") :]
        _require_tensorrt(self.name)
        from ..trt.runner import EngineRunner

        device = int(options.get("device", 0))
        suffix = self.model_path.suffix.lower()
        if suffix == ".engine":
            engine = self.model_path
        elif suffix == ".onnx":
            engine = self._engine_for_onnx(options, device)
        else:
            raise EdgeqError(f"{self.name} loads .engine or .onnx files, not '{self.model_path.name}'")
        self.runner = EngineRunner(engine, spec, self.precision, device)
        self.engine_path = engine

    def _engine_for_onnx(self, options: Dict[str, Any], device: int) -> Path:
        """The cached engine of this ONNX, (re)built when missing or stale."""
        from ...fileio import file_sha256
        from ..trt import compat
        from ..trt.build import build_engine, default_cache_path

        engine = self.model_path.with_name(f"{self.model_path.stem}.{self.name}.engine")
        if engine.is_file() and not options.get("rebuild", False):
            try:
                info = read_engine_info(engine)
            except EdgeqError:
                info = None
            if info is not None and info.source_onnx_sha256 == file_sha256(self.model_path):
                trt = compat.import_tensorrt()
                name, cc = compat.device_facts(device)
                if not mismatches(info, str(trt.__version__), name, cc, self.spec, self.precision):
                    return engine
        cache = options.get("calib_cache") or default_cache_path(engine)
        build_engine(
            self.model_path,
            engine,
            self.precision,
            calib_cache=cache,
            dla_core=options.get("dla_core"),
            device_index=device,
        )
        return engine

    @classmethod
    def read_spec(cls, path: Path) -> Tuple[ModelSpec, Dict[str, Any]]:
        """(spec, facts) of an ``.engine`` from its sidecar; needs no TensorRT."""
        info = read_engine_info(path)
        facts = {
            "precision": info.precision,
            "int8_mode": info.int8_mode,
            "dla_core": info.dla_core,
            "trt_version": info.trt_version,
            "device_name": info.device_name,
        }
        return info.model_spec, facts

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        return self.runner.run(batch)

    def close(self) -> None:
        runner = getattr(self, "runner", None)
        if runner is not None:
            runner.close()
            self.runner = None  # type: ignore[assignment]

    def _describe_impl(self) -> str:
        info = self.runner.info if getattr(self, "runner", None) is not None else None
        if info is None:
            return self.name
        mode = f" {info.int8_mode}" if info.int8_mode else ""
        dla = f", DLA core {info.dla_core}" if info.dla_core is not None else ""
        return f"{self.name} (TensorRT {info.trt_version}, {info.device_name}, {info.precision}{mode}{dla})"
