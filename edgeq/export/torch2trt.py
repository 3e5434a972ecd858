"""torch2trt conversion of an edgeq checkpoint (the Jetson path of the paper), for the ``torch2trt`` backend.

``torch2trt(model, [x], fp16_mode=..., int8_mode=..., int8_calib_dataset=..., max_batch_size=16)``
returns a ``TRTModule``. Its ``state_dict()`` holds the engine as a ``bytearray``, which
``torch.load(weights_only=True)`` accepts only from torch 2.5 (JetPack 5's torch is older), so
:func:`save_module` stores the engine OUTSIDE the pickle: ``<ckpt>.torch2trt-<precision>.engine``
(the serialized engine), ``<ckpt>.torch2trt-<precision>.pth`` (the rest of the state dict: names
and flatteners, plain lists and dicts) and ``.pth.json`` (build facts with the engine's sha256).
The backend (:mod:`edgeq.runtime.backends.torch2trt_backend`) reloads those files and calls
:func:`convert` only when they are missing or stale; this module registers :func:`convert` in
:mod:`edgeq.providers` at import, so the runtime calls it without importing the toolchain.

torch2trt picks its default calibrator by comparing version *strings* (``trt.__version__ >=
'5.1'``, False for "10.x"), so edgeq always passes ``int8_calib_algorithm=ENTROPY_CALIBRATION_2``.
INT8 calibration data: :class:`TorchCalibrationDataset`, the thin torch adapter over the one
feeder :class:`edgeq.runtime.calib_batches.CalibrationBatches`, on heightmaps drawn by
:func:`edgeq.data.calibration_set`. Needs torch with CUDA, TensorRT and torch2trt.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

from .. import providers
from ..errors import EdgeqError
from ..fileio import atomic_path, atomic_write_text, file_sha256
from ..runtime.calib_batches import CalibrationBatches
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from ..version import __version__


class TorchCalibrationDataset:
    """torch2trt's ``int8_calib_dataset``: item ``i`` = ``[(K, 4, R, R) tensor]`` (a list of input
    tensors, torch2trt's convention), the batch :class:`CalibrationBatches` makes of heightmap ``i``."""

    def __init__(self, batches: CalibrationBatches, device: str = "cuda") -> None:
        self.batches = batches
        self.device = device

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> List[Any]:
        import torch

        if not 0 <= i < len(self):
            raise IndexError(i)
        return [torch.from_numpy(self.batches.batch(i)).to(self.device)]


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
    full = dict(facts, engine=engine_path.name, engine_sha256=file_sha256(engine_path))
    atomic_write_text(
        saved.with_name(saved.name + ".json"), json.dumps(full, indent=2, sort_keys=True) + "\n"
    )


def convert(
    checkpoint: Any,
    spec: ModelSpec,
    saved: Path,
    facts: Dict[str, Any],
    precision: str = "fp16",
    calib_data: Optional[Union[str, Path]] = None,
    calib_images: int = 500,
    seed: int = 0,
) -> None:
    """Convert ``checkpoint`` (an :class:`edgeq.models.checkpoint.Checkpoint`) with torch2trt and
    write it to ``saved`` (:func:`save_module`); ``facts`` are the backend's reuse facts (they
    give ``max_batch_size``), stored with the edgeq version and (int8) the calibration set."""
    import tensorrt as trt
    import torch
    from torch2trt import torch2trt

    model = checkpoint.build_model().cuda().eval()
    x = torch.zeros((spec.num_rotations, 4, spec.input_size, spec.input_size), device="cuda")
    kwargs: Dict[str, Any] = {"fp16_mode": True, "max_batch_size": int(facts["max_batch_size"])}
    facts = dict(facts, edgeq_version=__version__)
    if precision == "int8":
        if calib_data is None:
            raise EdgeqError("torch2trt int8 needs calibration heightmaps: pass calib_data=DIR")
        from ..data.calibration import calibration_set

        heightmaps = calibration_set(calib_data, spec, int(calib_images), int(seed))
        dataset = TorchCalibrationDataset(CalibrationBatches(heightmaps, Preprocessor(spec)))
        # the algorithm explicitly: torch2trt's default compares version strings ('10.x' < '5.1')
        kwargs.update(
            int8_mode=True,
            int8_calib_dataset=dataset,
            int8_calib_algorithm=trt.CalibrationAlgoType.ENTROPY_CALIBRATION_2,
        )
        facts.update(calib_images=len(heightmaps), calib_data=heightmaps.description)
    with torch.no_grad():
        model_trt = torch2trt(model, [x], **kwargs)
        ref = model(x)
        got = model_trt(x)
    if tuple(got.shape) != tuple(ref.shape):
        raise EdgeqError(f"torch2trt module returns {tuple(got.shape)}; the model returns {tuple(ref.shape)}")
    save_module(model_trt, saved, facts)


providers.register("torch2trt", convert)  # the runtime's torch2trt backend converts with it
