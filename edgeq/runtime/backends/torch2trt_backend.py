"""Backend ``torch2trt``: an edgeq checkpoint converted with NVIDIA's torch2trt (Jetson path).

``torch2trt(model, [x], fp16_mode=..., int8_mode=..., int8_calib_dataset=..., max_batch_size=16)``
returns a ``TRTModule``. Its ``state_dict()`` holds the engine as a ``bytearray``, which
``torch.load(weights_only=True)`` accepts only from torch 2.5 (JetPack 5's torch is older), so
edgeq stores the engine OUTSIDE the pickle: ``<ckpt>.torch2trt-<precision>.engine`` (the
serialized engine), ``<ckpt>.torch2trt-<precision>.pth`` (the rest of the state dict: names
and flatteners, plain lists and dicts) and ``.pth.json`` (build facts with the engine's
sha256). Reloading reads the ``.pth`` with ``weights_only=True``, puts the engine bytes back and
calls ``TRTModule().load_state_dict``. A saved module is reused only when its facts (checkpoint
sha256, TensorRT version, GPU, engine sha256) match.

torch2trt source: github.com/NVIDIA-AI-IOT/torch2trt (not on the package index). Works from
v0.5.0 (19a3176) to master 4e820ae on TensorRT 8.5-10.x (10.x needs master, commit dedb240
"many trt 10 fixes" on); v0.4.0 builds implicit-batch networks whose calibrator copies one
sample per batch slot, so a 16-rotation item cannot be calibrated. torch2trt picks its default
calibrator by comparing version *strings* (``trt.__version__ >= '5.1'``, False for "10.x"),
so edgeq always passes ``int8_calib_algorithm=ENTROPY_CALIBRATION_2``. On TensorRT 11
``import torch2trt`` fails (it subclasses ``trt.IInt8Calibrator``, removed in 11): the backend
is then unavailable, with one line saying so.

INT8 calibration data: :class:`TorchCalibrationDataset`, whose item ``i`` is ``[tensor]`` (a
list of input tensors, torch2trt's convention), the 16-rotation batch the runtime's
Preprocessor makes of calibration heightmap ``i``. Options: ``precision`` (``fp16`` default,
``int8``), ``calib_data`` (a heightmap folder, int8), ``calib_images`` (default 500),
``rebuild``. Needs torch with CUDA and torch2trt; not on the torch-free runtime path.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ...errors import EdgeqError, first_line
from ...fileio import atomic_path, atomic_write_text
from ..preprocess import Preprocessor
from ..spec import ModelSpec
from .base import Backend

PRECISIONS = ("fp16", "int8")
MAX_BATCH = 16


class TorchCalibrationDataset:
    """torch2trt's ``int8_calib_dataset``: item ``i`` = ``[(K, 4, R, R) cuda tensor]``."""

    def __init__(self, heightmaps: Sequence[Any], spec: ModelSpec, device: str = "cuda") -> None:
        if len(heightmaps) < 1:
            raise EdgeqError("torch2trt int8 needs calibration heightmaps (option calib_data=DIR)")
        self.heightmaps = heightmaps
        self.pre = Preprocessor(spec)
        self.device = device

    def __len__(self) -> int:
        return len(self.heightmaps)

    def __getitem__(self, i: int) -> List[Any]:
        import torch

        if not 0 <= i < len(self):
            raise IndexError(i)
        color, depth = self.heightmaps[i]
        return [torch.from_numpy(self.pre(color, depth)).to(self.device)]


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

        raise EdgeqError(f"torch2trt does not import with TensorRT {getattr(trt, '__version__', '?')} "
                         f"({type(e).__name__}: {str(e).strip()[:120]}); torch2trt needs TensorRT 8.5-10.x") from None
    return trt, torch, torch2trt


def probe() -> Optional[str]:
    """Why torch2trt cannot start here (not installed, does not import, no CUDA torch), or None."""
    try:
        _, torch, _ = _import_torch2trt()
    except EdgeqError as e:
        return str(e)
    return None if torch.cuda.is_available() else "torch has no CUDA here (torch2trt needs an NVIDIA GPU / Jetson)"


def save_module(module: Any, saved: Path, facts: Dict[str, Any]) -> None:
    """Write a TRTModule as engine file + small state dict + facts, each atomically."""
    import torch

    state = dict(module.state_dict())
    engine = bytes(state.pop("engine"))
    engine_path = saved.with_suffix(".engine")
    with atomic_path(engine_path) as tmp:
        tmp.write_bytes(engine)
    with atomic_path(saved) as tmp:
        torch.save(state, str(tmp))
    from ...fileio import file_sha256

    full = dict(facts, engine=engine_path.name, engine_sha256=file_sha256(engine_path))
    atomic_write_text(saved.with_name(saved.name + ".json"), json.dumps(full, indent=2, sort_keys=True) + "\n")


def load_state(saved: Path) -> Dict[str, Any]:
    """The TRTModule state dict of ``save_module``'s files, read with ``weights_only=True``."""
    import torch

    engine_path = saved.with_suffix(".engine")
    try:
        state = torch.load(str(saved), map_location="cpu", weights_only=True)
        engine = engine_path.read_bytes()
    except (RuntimeError, pickle.UnpicklingError, KeyError, EOFError, OSError) as e:
        raise EdgeqError(f"cannot load torch2trt module '{saved.name}': {first_line(e)}; rebuild it (option rebuild=True)") from None
    if not isinstance(state, dict) or "engine" in state:
        raise EdgeqError(f"'{saved.name}' is not an edgeq torch2trt module (engine stored beside it); rebuild it (option rebuild=True)")
    state["engine"] = bytearray(engine)
    return state


def _facts(trt_version: str, ckpt_sha: str, precision: str, spec: ModelSpec, device_name: str) -> Dict[str, Any]:
    from ... import __version__

    return {"format": "edgeq-torch2trt", "trt_version": trt_version, "device_name": device_name,
            "precision": precision, "source_sha256": ckpt_sha, "spec": spec.to_dict(), "edgeq_version": __version__,
            "max_batch_size": MAX_BATCH}


class Torch2TRTBackend(Backend):
    """A torch2trt ``TRTModule`` of an edgeq checkpoint, on the GPU."""

    OPTIONS: Tuple[str, ...] = ("precision", "rebuild", "calib_data", "calib_images", "seed", "device")

    name = "torch2trt"

    def __init__(self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **options: Any) -> None:
        super().__init__(model_path, spec, threads, **options)
        precision = str(options.get("precision", "fp16"))
        if precision not in PRECISIONS:
            raise EdgeqError(f"torch2trt precision '{precision}' is not accepted; valid: {', '.join(PRECISIONS)}")
        self.precision = precision
        trt, torch, t2t = _import_torch2trt()
        if not torch.cuda.is_available():
            raise EdgeqError("torch2trt needs torch with CUDA (a Jetson's JetPack torch or an NVIDIA GPU)")
        self.torch = torch
        ckpt = options.get("checkpoint")
        if ckpt is None:
            from ...models.checkpoint import load

            ckpt = load(self.model_path)
        saved = self.model_path.with_name(f"{self.model_path.stem}.torch2trt-{precision}.pth")
        facts = _facts(str(trt.__version__), ckpt.sha256, precision, spec, torch.cuda.get_device_name(0))
        if not self._reusable(saved, facts) or options.get("rebuild", False):
            self._convert(ckpt, saved, facts, options)
        self.module = t2t.TRTModule()
        self.module.load_state_dict(load_state(saved))

    probe = staticmethod(probe)

    @staticmethod
    def _reusable(saved: Path, facts: Dict[str, Any]) -> bool:
        from ...fileio import file_sha256

        side, engine = saved.with_name(saved.name + ".json"), saved.with_suffix(".engine")
        if not saved.is_file() or not side.is_file() or not engine.is_file():
            return False
        try:
            have = json.loads(side.read_text(encoding="utf-8"))
        except ValueError:
            return False
        keys = ("trt_version", "device_name", "precision", "source_sha256", "spec")
        return all(have.get(k) == facts[k] for k in keys) and have.get("engine_sha256") == file_sha256(engine)

    def _convert(self, ckpt: Any, saved: Path, facts: Dict[str, Any], options: Dict[str, Any]) -> None:
        """torch2trt conversion as documented; writes the state dict and its facts atomically."""
        import tensorrt as trt
        from torch2trt import torch2trt

        torch = self.torch
        model = ckpt.build_model().cuda().eval()
        x = torch.zeros(self.input_shape, device="cuda")
        kwargs: Dict[str, Any] = {"fp16_mode": True, "max_batch_size": MAX_BATCH}
        if self.precision == "int8":
            data = options.get("calib_data")
            if data is None:
                raise EdgeqError("torch2trt int8 needs calibration heightmaps: pass calib_data=DIR")
            from ...data import open_source

            source = open_source(data)
            n = min(int(options.get("calib_images", 500)), len(source))
            from ...data import Subset

            subset = Subset(source, source.draw(n, seed=int(options.get("seed", 0))))
            # the algorithm explicitly: torch2trt's default compares version strings ('10.x' < '5.1')
            kwargs.update(int8_mode=True, int8_calib_dataset=TorchCalibrationDataset(subset, self.spec),
                          int8_calib_algorithm=trt.CalibrationAlgoType.ENTROPY_CALIBRATION_2)
            facts = dict(facts, calib_images=n, calib_data=source.description)
        with torch.no_grad():
            model_trt = torch2trt(model, [x], **kwargs)
            ref = model(x)
            got = model_trt(x)
        if tuple(got.shape) != tuple(ref.shape):
            raise EdgeqError(f"torch2trt module returns {tuple(got.shape)}; the model returns {tuple(ref.shape)}")
        save_module(model_trt, saved, facts)

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            out = self.module(torch.from_numpy(batch).cuda())
        return out.float().cpu().numpy()

    def close(self) -> None:
        self.module = None  # type: ignore[assignment]

    def describe(self) -> str:
        return f"torch2trt ({self.precision}, max batch {MAX_BATCH})"
