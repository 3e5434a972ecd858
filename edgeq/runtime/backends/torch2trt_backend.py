"""Backend ``torch2trt``: an edgeq checkpoint converted with NVIDIA's torch2trt (Jetson path).

The backend runs a saved ``TRTModule``: ``<ckpt>.torch2trt-<precision>.engine`` (the serialized
engine), ``<ckpt>.torch2trt-<precision>.pth`` (the rest of its state dict, plain lists and dicts)
and ``.pth.json`` (build facts with the engine's sha256), written by
:func:`edgeq.export.torch2trt.save_module`. It reads the ``.pth`` with ``weights_only=True``
(torch2trt keeps the engine as a ``bytearray``, which ``weights_only`` accepts only from torch
2.5, hence the engine outside the pickle), puts the engine bytes back and calls
``TRTModule().load_state_dict``. A saved module is reused only when its facts (checkpoint
sha256, TensorRT version, GPU, precision, spec, engine sha256) match; otherwise the backend
converts the checkpoint, which the backend table read (``loaded``), with the conversion the
toolchain registers in :mod:`edgeq.providers` (:func:`edgeq.export.torch2trt.convert`: torch2trt
itself, the calibration set); the runtime does not import it.

torch2trt source: github.com/NVIDIA-AI-IOT/torch2trt (not on the package index). Works from
v0.5.0 (19a3176) to master 4e820ae on TensorRT 8.5-10.x (10.x needs master, commit dedb240
"many trt 10 fixes" on); v0.4.0 builds implicit-batch networks whose calibrator copies one
sample per batch slot, so a 16-rotation item cannot be calibrated. On TensorRT 11
``import torch2trt`` fails (it subclasses ``trt.IInt8Calibrator``, removed in 11): the backend
is then unavailable, with one line saying so.

Options: ``precision`` (``fp16`` default, ``int8``), ``calib_data`` (a heightmap folder, int8),
``calib_images`` (default 500), ``seed``, ``rebuild``, ``device``. Needs torch with CUDA and
torch2trt; not on the torch-free runtime path.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ...fileio import file_sha256
from ..spec import ModelSpec
from .base import Backend, Feeds

PRECISIONS = ("fp16", "int8")
MAX_BATCH = 16  # the decision batch (torch2trt's max_batch_size)


def _import_torch2trt() -> Any:
    """(tensorrt, torch, torch2trt module); MissingDependency / one-line EdgeqError otherwise."""
    try:
        import tensorrt as trt
        import torch
        import torch2trt
    except ImportError as e:
        from . import backend_info, missing

        raise missing(backend_info("torch2trt"), library=(e.name or "torch2trt").split(".")[0]) from None
    except Exception as e:  # noqa: BLE001 - e.g. AttributeError on TensorRT 11: one line, backend unavailable
        import tensorrt as trt

        raise EdgeqError(
            f"torch2trt does not import with TensorRT {getattr(trt, '__version__', '?')} "
            f"({type(e).__name__}: {str(e).strip()[:120]}); torch2trt needs TensorRT 8.5-10.x"
        ) from None
    return trt, torch, torch2trt


def probe() -> Optional[str]:
    """Why torch2trt cannot start here (not installed, does not import, no CUDA torch), or None."""
    try:
        _, torch, _ = _import_torch2trt()
    except EdgeqError as e:
        return str(e)
    return (
        None
        if torch.cuda.is_available()
        else "torch has no CUDA here (torch2trt needs an NVIDIA GPU / Jetson)"
    )


def load_state(saved: Path) -> Dict[str, Any]:
    """The TRTModule state dict of the files :func:`edgeq.export.torch2trt.save_module` wrote, read
    with ``weights_only=True``."""
    import torch

    engine_path = saved.with_suffix(".engine")
    try:
        state = torch.load(str(saved), map_location="cpu", weights_only=True)
        engine = engine_path.read_bytes()
    except (RuntimeError, pickle.UnpicklingError, KeyError, EOFError, OSError) as e:
        raise EdgeqError(
            f"cannot load torch2trt module '{saved.name}': {first_line(e)}; rebuild it (option rebuild=True)"
        ) from None
    if not isinstance(state, dict) or "engine" in state:
        raise EdgeqError(
            f"'{saved.name}' is not an edgeq torch2trt module (engine stored beside it); rebuild it "
            "(option rebuild=True)"
        )
    state["engine"] = bytearray(engine)
    return state


def reuse_facts(
    trt_version: str, ckpt_sha: str, precision: str, spec: ModelSpec, device_name: str
) -> Dict[str, Any]:
    """The facts a saved module must match to be reused (the conversion stores them with more)."""
    return {
        "format": "edgeq-torch2trt",
        "trt_version": trt_version,
        "device_name": device_name,
        "precision": precision,
        "source_sha256": ckpt_sha,
        "spec": spec.to_dict(),
        "max_batch_size": MAX_BATCH,
    }


class Torch2TRTBackend(Backend):
    """A torch2trt ``TRTModule`` of an edgeq checkpoint, on the GPU."""

    OPTIONS: Tuple[str, ...] = ("precision", "rebuild", "calib_data", "calib_images", "seed", "device")

    name = "torch2trt"

    def __init__(
        self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **kwargs: Any
    ) -> None:
        super().__init__(model_path, spec, threads, **kwargs)
        options = self.options
        precision = str(options.get("precision", "fp16"))
        if precision not in PRECISIONS:
            raise EdgeqError(
                f"torch2trt precision '{precision}' is not accepted; valid: {', '.join(PRECISIONS)}"
            )
        self.precision = self.compute = precision
        trt, torch, t2t = _import_torch2trt()
        if not torch.cuda.is_available():
            raise EdgeqError("torch2trt needs torch with CUDA (a Jetson's JetPack torch or an NVIDIA GPU)")
        self.torch = torch
        ckpt = self.loaded
        if ckpt is None:
            raise EdgeqError(
                f"{self.name}: no checkpoint was handed in for '{self.model_path.name}' "
                "(build it with edgeq.runtime.backends.open_backend, which reads the checkpoint)"
            )
        saved = self.model_path.with_name(f"{self.model_path.stem}.torch2trt-{precision}.pth")
        facts = reuse_facts(str(trt.__version__), ckpt.sha256, precision, spec, torch.cuda.get_device_name(0))
        if not self._reusable(saved, facts) or options.get("rebuild", False):
            from . import _provided, backend_info

            convert = _provided("torch2trt", backend_info(self.name))  # the toolchain's (edgeq.providers)
            convert(
                ckpt,
                spec,
                saved,
                facts,
                precision,
                options.get("calib_data"),
                int(options.get("calib_images", 500)),
                int(options.get("seed", 0)),
            )
        self.module = t2t.TRTModule()
        self.module.load_state_dict(load_state(saved))

    probe = staticmethod(probe)

    @staticmethod
    def _reusable(saved: Path, facts: Dict[str, Any]) -> bool:
        side, engine = saved.with_name(saved.name + ".json"), saved.with_suffix(".engine")
        if not saved.is_file() or not side.is_file() or not engine.is_file():
            return False
        try:
            have = json.loads(side.read_text(encoding="utf-8"))
        except ValueError:
            return False
        keys = ("trt_version", "device_name", "precision", "source_sha256", "spec")
        return all(have.get(k) == facts[k] for k in keys) and have.get("engine_sha256") == file_sha256(engine)

    def _infer_impl(self, feeds: Feeds) -> Dict[str, np.ndarray]:
        torch = self.torch
        with torch.no_grad():
            out = self.module(torch.from_numpy(feeds[self.input_name]).cuda())
        return {self.output_name: out.float().cpu().numpy()}

    def close(self) -> None:
        self.module = None  # type: ignore[assignment]

    def _describe_impl(self) -> str:
        return f"torch2trt ({self.precision}, max batch {MAX_BATCH})"
