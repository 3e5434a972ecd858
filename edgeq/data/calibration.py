"""Calibration heightmaps: "n heightmaps from a folder or synthetic tabletops", in one place.

Every INT8 path draws its calibration set here: ``edgeq calibrate`` (ONNX Runtime, through
:func:`edgeq.quant.ptq.resolve_source`), ``edgeq build-engine`` (TensorRT implicit INT8,
:mod:`edgeq.engine`) and the torch2trt conversion (:mod:`edgeq.export.torch2trt`). The batches
made of them come from the one feeder :class:`edgeq.runtime.calib_batches.CalibrationBatches`.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Union

from ..errors import EdgeqError
from ..runtime.spec import ModelSpec
from .readers import open_source
from .source import HeightmapSource, Subset
from .synth import SynthSource

#: What ``data`` may be: a source, None or ``"synth"``, a policy-state ``.npz``, a heightmap folder.
CalibrationData = Union[None, str, Path, HeightmapSource]


def calibration_source(data: CalibrationData, spec: ModelSpec, count: int, seed: int) -> HeightmapSource:
    """Where calibration heightmaps come from: the given source; a policy-state ``.npz``; a
    folder's source (a VPG log: only its executed states); or (None / ``"synth"``) ``count``
    synthetic tabletops of ``seed`` on the model's heightmap grid."""
    if isinstance(data, HeightmapSource):
        return data
    if data is None or str(data) == "synth":
        return SynthSource(count, seed, spec.heightmap_size, spec.resolution, spec.workspace)
    from .policy_states import executed_states, load_cache

    if Path(data).suffix == ".npz" and Path(data).is_file():  # a policy-state cache
        states = load_cache(Path(data))
        if states is None:
            raise EdgeqError(f"'{data}' is not a policy-state file")
        return states
    return executed_states(open_source(data))


def calibration_set(data: CalibrationData, spec: ModelSpec, n: int, seed: int = 0) -> HeightmapSource:
    """``n`` calibration heightmaps: ``n`` synthetic tabletops, or ``n`` drawn at random with
    ``seed`` from :func:`calibration_source` (all of them when it holds fewer)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise EdgeqError(
            f"calibration image count {n!r} is not accepted; expected a positive int (paper: 500)"
        )
    source = calibration_source(data, spec, n, seed)
    if isinstance(source, SynthSource) and len(source) == n:
        return source
    return Subset(source, source.draw(min(n, len(source)), seed))
