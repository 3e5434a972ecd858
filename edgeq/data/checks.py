"""Calibration and comparison data checked like run-time data, before any work.

``Runtime.step`` refuses a heightmap of the wrong shape or dtype and one whose depth can only be
in the wrong unit (:func:`edgeq.runtime.bounds.max_heightmap_depth`). :func:`check_heightmaps`
applies the same rules to every heightmap ``calibrate`` and ``compare`` are about to use, once,
before the first network call, so a millimetre log or a mismatched file is one line naming it,
not a failure minutes into a run (or, worse, ranges calibrated on the wrong unit). Torch-free.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..errors import EdgeqError
from ..runtime.bounds import depth_range_error, max_heightmap_depth
from .source import HeightmapSource, Subset


def check_heightmaps(
    source: HeightmapSource, indices: Sequence[int], spec: Any, progress: bool = False
) -> None:
    """Every chosen heightmap has the model's size, uint8 RGB and float depth in metres within
    the workspace's depth range; the first that does not is one :class:`EdgeqError`."""
    from ..progress import progress_bar
    from .synth import SynthSource

    base = source.source if isinstance(source, Subset) else source
    if isinstance(base, SynthSource):  # generated here, from the spec's own workspace
        return
    size = tuple(spec.heightmap_size)
    limit = max_heightmap_depth(spec.workspace)
    colors, depths = getattr(base, "colors", None), getattr(base, "depths", None)
    if isinstance(colors, np.ndarray) and isinstance(depths, np.ndarray) and not isinstance(source, Subset):
        _check_arrays(source, colors, depths, indices, spec)
        return
    with progress_bar("checking heightmaps", len(indices), progress and len(indices) >= 100) as advance:
        for i in indices:
            _, depth = source.check(i, size)
            top = float(np.nanmax(depth)) if depth.size and not np.isnan(depth).all() else 0.0
            if top > limit:
                raise EdgeqError(depth_range_error(top, spec.workspace, f"'{source.name_of(i)}'"))
            advance(1)


def _check_arrays(
    source: HeightmapSource,
    colors: np.ndarray,
    depths: np.ndarray,
    indices: Sequence[int],
    spec: Any,
) -> None:
    """The same checks, vectorised, on states held in memory (a policy-state file)."""
    size = tuple(spec.heightmap_size)
    limit = max_heightmap_depth(spec.workspace)
    where = getattr(source, "description", "heightmaps")
    if colors.dtype != np.uint8 or colors.ndim != 4 or colors.shape[3] != 3:
        raise EdgeqError(
            f"{where}: colors are {colors.dtype} {colors.shape}; expected uint8 (N, H, W, 3) RGB"
        )
    if depths.ndim != 3 or not np.issubdtype(depths.dtype, np.floating):
        raise EdgeqError(
            f"{where}: depths are {depths.dtype} {depths.shape}; expected float (N, H, W) metres"
        )
    if colors.shape[1:3] != size or depths.shape[1:] != size:
        raise EdgeqError(
            f"{where}: heightmaps are {colors.shape[1]}x{colors.shape[2]}, but the model expects "
            f"{size[0]}x{size[1]} (all heightmaps must match the model's heightmap_size)"
        )
    if len(colors) != len(depths):
        raise EdgeqError(
            f"{where}: {len(colors)} colour and {len(depths)} depth heightmaps; expected the same number"
        )
    idx = np.asarray(list(indices), dtype=np.int64)
    if idx.size == 0:
        return
    if idx.min() < -len(depths) or idx.max() >= len(depths):
        raise EdgeqError(f"{where}: heightmap index out of range ({len(depths)} heightmaps)")
    chosen = depths[idx]
    if np.isinf(chosen).any():
        raise EdgeqError(f"{where}: depth has infinite values; expected finite metres")
    with np.errstate(invalid="ignore"):
        tops = np.nanmax(chosen.reshape(len(idx), -1), axis=1) if chosen.size else np.zeros(len(idx))
    tops = np.nan_to_num(tops, nan=0.0)
    bad = np.flatnonzero(tops > limit)
    if bad.size:
        i = int(idx[bad[0]])
        raise EdgeqError(depth_range_error(float(tops[bad[0]]), spec.workspace, f"{where}, state {i}"))
