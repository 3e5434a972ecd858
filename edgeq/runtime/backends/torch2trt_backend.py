"""Backend ``torch2trt``: an edgeq checkpoint converted with NVIDIA's torch2trt (Jetson path).

``torch2trt(model, [x], fp16_mode=..., int8_mode=..., int8_calib_dataset=..., max_batch_size=16)``
returns a ``TRTModule``; edgeq saves its ``state_dict()`` beside the checkpoint as
``<ckpt>.torch2trt-<precision>.pth`` (+ ``.json`` build facts) and reloads it with
``TRTModule().load_state_dict(torch.load(path, weights_only=True))``, as torch2trt documents.
A saved module is reused only when its facts (checkpoint sha256, TensorRT version, GPU) match.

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
from typing import Any, Dict, List, Optional, Sequence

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


def _facts(trt_version: str, ckpt_sha: str, precision: str, spec: ModelSpec, device_name: str) -> Dict[str, Any]:
    from ... import __version__

    return {"format": "edgeq-torch2trt", "trt_version": trt_version, "device_name": device_name,
            "precision": precision, "source_sha256": ckpt_sha, "spec": spec.to_dict(), "edgeq_version": __version__,
            "max_batch_size": MAX_BATCH}


class Torch2TRTBackend(Backend):
    """A torch2trt ``TRTModule`` of an edgeq checkpoint, on the GPU."""

    name = "torch2trt"

    def __init__(self, model_path: Path, spec: ModelSpec, threads: Optional[int] = None, **options: Any) -> None:
        super().__init__(model_path, spec, threads, **options)
        precision = str(options.get("precision", "fp16"))
        if precision not in PRECISIONS:
            raise EdgeqError(f"torch2trt precision '{precision}' is not accepted; valid: {', '.join(PRECISIONS)}")
        self.precision = precision
        try:
            import tensorrt as trt
            import torch
            from torch2trt import TRTModule
        except ImportError as e:
            from . import backend_info, missing

            raise missing(backend_info("torch2trt"), library=(e.name or "torch2trt").split(".")[0]) from None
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
        self.module = TRTModule()
        try:
            self.module.load_state_dict(torch.load(str(saved), map_location="cuda", weights_only=True))
        except (RuntimeError, pickle.UnpicklingError, KeyError, EOFError, OSError) as e:
            raise EdgeqError(f"cannot load torch2trt module '{saved.name}': {first_line(e)}; rebuild it (option rebuild=True)") from None

    @staticmethod
    def _reusable(saved: Path, facts: Dict[str, Any]) -> bool:
        side = saved.with_name(saved.name + ".json")
        if not saved.is_file() or not side.is_file():
            return False
        try:
            have = json.loads(side.read_text(encoding="utf-8"))
        except ValueError:
            return False
        keys = ("trt_version", "device_name", "precision", "source_sha256", "spec")
        return all(have.get(k) == facts[k] for k in keys)

    def _convert(self, ckpt: Any, saved: Path, facts: Dict[str, Any], options: Dict[str, Any]) -> None:
        """torch2trt conversion as documented; writes the state dict and its facts atomically."""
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
            kwargs.update(int8_mode=True, int8_calib_dataset=TorchCalibrationDataset(subset, self.spec))
            facts = dict(facts, calib_images=n, calib_data=source.description)
        with torch.no_grad():
            model_trt = torch2trt(model, [x], **kwargs)
            ref = model(x)
            got = model_trt(x)
        if tuple(got.shape) != tuple(ref.shape):
            raise EdgeqError(f"torch2trt module returns {tuple(got.shape)}; the model returns {tuple(ref.shape)}")
        with atomic_path(saved) as tmp:
            torch.save(model_trt.state_dict(), str(tmp))
        atomic_write_text(saved.with_name(saved.name + ".json"), json.dumps(facts, indent=2, sort_keys=True) + "\n")

    def _infer_impl(self, batch: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            out = self.module(torch.from_numpy(batch).cuda())
        return out.float().cpu().numpy()

    def close(self) -> None:
        self.module = None  # type: ignore[assignment]

    def describe(self) -> str:
        return f"torch2trt ({self.precision}, max batch {MAX_BATCH})"
