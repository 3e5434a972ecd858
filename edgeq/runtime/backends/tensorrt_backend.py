"""TensorRT backends ``trt-fp16``, ``trt-int8`` and ``trt-fp32`` (NVIDIA GPUs, Jetson). Torch-free, Py 3.8.

A backend loads either

- an engine ``X.engine`` built by ``edgeq build-engine`` (its sidecar ``X.engine.json`` gives
  the spec and is checked against this TensorRT and GPU: a mismatch is refused, not crashed), or
- an edgeq ``X.onnx``: the engine is built on first use into ``X.trt-fp16.engine`` /
  ``X.trt-int8.engine`` beside it and reused while its sidecar still matches (same ONNX hash,
  TensorRT, GPU). ``trt-int8`` on a QDQ ONNX builds explicit INT8; on an fp32 ONNX it needs the
  calibration cache ``X.trt-int8.calib`` (made by ``edgeq build-engine --precision int8``).

A stale engine is rebuilt with the optimisation profile it had (a float twin's ``batch_range``:
1..K rotations tuned for the same k) and keeps the command that rebuilds it by hand.

An engine of several named inputs (the cells graph's engine of ``edgeq build-engine --refine``,
``trt-fp32``: fp32 with TF32 off, so its decisions are the CPU's fp32 ones) runs through the same
backend: its sidecar's profile gives the inputs and the batch range (:class:`CellsEngineRunner`).

Options (``Runtime(..., **options)``): ``dla_core`` (int, builds only), ``device`` (CUDA index),
``calib_cache`` (path), ``rebuild`` (bool: ignore a cached engine).

Every row works through the generic backend interface (``infer(feeds)``), so everything built on
:func:`edgeq.runtime.backends.open_backend` (``Runtime``, ``edgeq bench``, ``edgeq compare
--backend-b trt-int8``) runs them unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, MissingDependency
from ..spec import ModelSpec
from ..trt.engine_info import mismatches, read_engine_info
from . import GRAPH_KIND
from .base import Backend, Feeds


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
        if self.name not in ("trt-fp16", "trt-int8", "trt-fp32"):
            raise EdgeqError(f"TensorRTBackend serves trt-fp16, trt-int8 and trt-fp32, not '{self.name}'")
        self.precision = self.compute = self.name[len("trt-") :]
        _require_tensorrt(self.name)
        from ..trt.runner import CellsEngineRunner, EngineRunner

        device = int(options.get("device", 0))
        suffix = self.model_path.suffix.lower()
        if suffix == ".engine":
            engine = self.model_path
        elif suffix == ".onnx":
            engine = self._engine_for_onnx(options, device)
        else:
            raise EdgeqError(f"{self.name} loads .engine or .onnx files, not '{self.model_path.name}'")
        self.engine_path = engine
        if self.graph:  # an engine of several named inputs (its sidecar's profile)
            self.runner: Any = CellsEngineRunner(engine, spec, self.precision, device)
            r = self.runner
            self.inputs = {n: tuple(r.tails[n]) for n in r.input_names}
            self.outputs = {r.output_name: tuple(r.out_shape[1:])}
            self.min_batch, self.max_batch, self.any_batch = r.min_batch, r.max_batch, True
        else:
            self.runner = EngineRunner(engine, spec, self.precision, device)
            self.inputs = {self.runner.input_name: next(iter(self.inputs.values()))}
            self.outputs = {self.runner.output_name: next(iter(self.outputs.values()))}
            self.any_batch = self.runner.dynamic

    def _engine_for_onnx(self, options: Dict[str, Any], device: int) -> Path:
        """The cached engine of this ONNX, (re)built when missing or stale."""
        from ...fileio import file_sha256
        from ..trt import compat
        from ..trt.build import EngineOptions, Int8Calibration, build_engine, default_cache_path

        engine = self.model_path.with_name(f"{self.model_path.stem}.{self.name}.engine")
        info = None
        if engine.is_file():
            try:
                info = read_engine_info(engine)
            except EdgeqError:
                info = None
        if info is not None and not options.get("rebuild", False):
            if info.source_onnx_sha256 == file_sha256(self.model_path):
                trt = compat.import_tensorrt()
                name, cc = compat.device_facts(device)
                if not mismatches(info, str(trt.__version__), name, cc, self.spec, self.precision):
                    return engine
        # a stale engine is rebuilt as it was built: its profile (a twin's 1..K tuned for k) and
        # the command that rebuilds it by hand
        kept = info if info is not None and info.precision == self.precision else None
        cache = options.get("calib_cache") or default_cache_path(engine)
        build = EngineOptions(
            precision=self.precision,
            dla_core=options.get("dla_core"),
            device_index=device,
            batch_opt=kept.batch_range[1] if kept is not None and kept.batch_range else None,
            rebuild=kept.rebuild if kept is not None else "",
        )
        build_engine(self.model_path, engine, build, Int8Calibration(cache=cache))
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
            "source_onnx_sha256": info.source_onnx_sha256,
            "input_name": info.input_name,
            "output_name": info.output_name,
        }
        if info.profile:
            facts["kind"] = GRAPH_KIND
        return info.model_spec, facts

    def _infer_impl(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        if self.graph:
            return {self.output_name: self.runner.run(feeds)}
        return {self.output_name: self.runner.run(feeds[self.input_name])}

    def facts(self) -> Dict[str, Any]:
        info = self.runner.info if getattr(self, "runner", None) is not None else None
        extra = {"device": info.device_name, "trt_version": info.trt_version} if info is not None else {}
        return dict(super().facts(), engine=self.engine_path.name, **extra)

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
        mode += ", TF32 off" if info.precision == "fp32" else ""
        dla = f", DLA core {info.dla_core}" if info.dla_core is not None else ""
        blocks = f", {self.engine_path.name}: {self.min_batch}..{self.max_batch} blocks" if self.graph else ""
        facts = f"TensorRT {info.trt_version}, {info.device_name}, {info.precision}{mode}{dla}{blocks}"
        return f"{self.name} ({facts})"
