"""Model files for a benchmark: the checkpoint, its fp32 ONNX and its INT8 QDQ ONNX, made on demand.

A benchmark names one model source (a zoo architecture with initial weights, a checkpoint, or an
ONNX file) and several backends, each of which loads a different kind of file: ``.pt`` (torch,
vpg-loop), fp32 ``.onnx`` (ort-fp32), INT8 QDQ ``.onnx`` (ort-int8, openvino, trt-int8). This
module derives whichever a backend needs, with the project's own tools: ``edgeq.models.checkpoint``
(initial weights), ``edgeq.export.export_onnx`` (fp32) and ``edgeq.quant.ptq`` (INT8),
and caches the results under ``export/bench/`` keyed by architecture + seed or file hash.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Dict, Optional, Union

from ..errors import EdgeqError
from ..fileio import check_regular, file_sha256
from ..runtime.backends import FP32, INT8, BackendInfo

PT = "pt"
DEFAULT_CACHE = Path("export") / "bench"
CALIBRATION_IMAGES = 64  # synthetic tabletops; the paper used 1000 (timings do not depend on it)


def needed_kind(info: BackendInfo) -> str:
    """Which file a backend runs in a benchmark: ``pt``, ``fp32`` or ``int8-qdq`` (INT8 preferred)."""
    if ".pt" in info.suffixes and ".onnx" not in info.suffixes:
        return PT
    return INT8 if INT8 in info.precisions else FP32


def auto_backend(model: Optional[Path], arch: Optional[str], threads: Optional[int] = None) -> str:
    """What ``--backend auto`` means for one model: the row the runtime's one rule picks here
    (:func:`edgeq.runtime.backends.choose`; with no file yet, ``--arch``: the rule for an fp32 model)."""
    from ..runtime.backends import choose

    return choose("auto", model, threads, kind=None if model is not None else FP32).info.name


class ModelFiles:
    """The files of one model source, derived lazily and cached on disk."""

    def __init__(
        self,
        source: Union[str, Path],
        seed: int = 0,
        cache_dir: Path = DEFAULT_CACHE,
        calibration_images: int = CALIBRATION_IMAGES,
        progress: bool = False,
        quantize: bool = False,
    ) -> None:
        self.quantize = bool(quantize)  # may an INT8 copy of an fp32 file be made (--quantize)?
        self.source_kind: Optional[str] = None  # the kind of a model file given (None: a zoo arch, an engine)
        self.cache_dir = Path(cache_dir)
        self.seed = int(seed)
        self.calibration_images = int(calibration_images)
        self.progress = progress
        self.files: Dict[str, Path] = {}
        path = Path(source)
        if path.suffix.lower() in (".pt", ".pth", ".onnx", ".engine"):
            check_regular(path, "model file")  # missing, a folder or a FIFO: named as what it is
            self.label = path.name
            self.stem = f"{path.stem}-{_sha8(path)}"
            if path.suffix.lower() in (".pt", ".pth"):
                self.files[PT] = path
                self.source_kind = PT
            elif (
                path.suffix.lower() == ".engine"
            ):  # a built TensorRT engine: the trt-* backends load it as is
                self.files[FP32] = self.files[INT8] = path
            else:
                from ..runtime.backends import model_precision

                self.source_kind = model_precision(path)
                self.files[self.source_kind] = path
        else:
            from ..models import model_info

            self.arch = model_info(str(source)).name  # did-you-mean on a bad name
            self.label = f"{self.arch} (initial weights, seed {self.seed})"
            self.stem = f"{self.arch}-s{self.seed}"

    def kind_for(self, info: BackendInfo) -> str:
        """The file ``info``'s backend runs: the given file as it is when the backend runs its
        precision (openvino on an fp32 .onnx times fp32), else :func:`needed_kind`."""
        if self.source_kind in info.precisions:
            return str(self.source_kind)
        return needed_kind(info)

    def conversion(self, kind: str) -> Optional[str]:
        """What making ``kind`` would change about the given model (lower its precision), or None."""
        if kind != INT8 or INT8 in self.files or self.source_kind is None:
            return None
        return (
            f"an INT8 copy of '{self.label}' ({self.source_kind}), calibrated on {self.calibration_images} "
            f"synthetic tabletops (seed {self.seed})"
        )

    def check(self, kind: str, backend: str) -> None:
        """Refuse a precision conversion that was not asked for (``--quantize``)."""
        what = self.conversion(kind)
        if what is not None and not self.quantize:
            raise EdgeqError(
                f"backend '{backend}' runs INT8 files, and '{self.label}' is {self.source_kind}; give an "
                f"INT8 file ({backend}@FILE.int8.onnx, made by edgeq calibrate) or quantize=True "
                f"to time {what}",
                params=("quantize",),
            )

    def get(self, kind: str) -> Path:
        """The file of ``kind`` (``pt`` | ``fp32`` | ``int8-qdq``), making it if needed."""
        if kind in self.files:
            return self.files[kind]
        if kind == PT:
            if not hasattr(self, "arch"):
                raise EdgeqError(
                    f"this backend needs a checkpoint (.pt), but the model is '{self.label}'; "
                    "give a checkpoint (.pt) or arch=NAME",
                    params=("arch",),
                )
            path = self.cache_dir / f"{self.stem}.pt"
            if not path.is_file():
                from ..models.checkpoint import init_checkpoint

                init_checkpoint(path, self.arch, self.seed)
        elif kind == FP32:
            if INT8 in self.files and PT not in self.files and not hasattr(self, "arch"):
                raise EdgeqError(
                    f"'{self.label}' is already INT8; an fp32 backend needs the fp32 .onnx or the checkpoint"
                )
            path = self.cache_dir / f"{self.stem}.onnx"
            if not path.is_file():
                _export(self.get(PT), path)
        elif kind == INT8:
            self.check(kind, "int8")
            path = self.cache_dir / f"{self.stem}.int8.onnx"
            if not path.is_file():
                _quantize(self.get(FP32), path, self.calibration_images, self.seed, self.progress)
        else:
            raise EdgeqError(f"unknown model file kind '{kind}'; valid: {PT}, {FP32}, {INT8}")
        self.files[kind] = path
        return path


def _sha8(path: Path) -> str:
    return file_sha256(path)[:8]


def _export(checkpoint: Path, out: Path) -> None:
    if importlib.util.find_spec("edgeq.export") is None:
        raise EdgeqError(
            "exporting needs edgeq.export, which this installation lacks; give an .onnx file as the model"
        )
    from ..export import export_onnx

    export_onnx(checkpoint, out)


def _quantize(fp32: Path, out: Path, images: int, seed: int, progress: bool) -> None:
    """INT8 QDQ copy of ``fp32`` calibrated on synthetic tabletops, by ``edgeq.quant.ptq``."""
    try:
        from ..quant.ptq import CalibrationOptions, calibrate
    except ImportError:
        raise EdgeqError(
            "INT8 preparation needs edgeq.quant.ptq, which this installation lacks; "
            "give an INT8 .onnx file (edgeq calibrate) as the model"
        ) from None
    opts = CalibrationOptions(images=images, seed=seed, heldout=0)
    calibrate(fp32, None, opts, out, progress=progress)
    if not Path(out).is_file():
        raise EdgeqError(f"calibration did not write '{out}'")
