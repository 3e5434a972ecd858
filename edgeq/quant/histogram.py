"""ONNX Runtime's histogram of |x| for percentile calibration, without numpy's sort."""

from __future__ import annotations

from typing import Any, Dict, Sequence

import numpy as np


def _collector_base() -> Any:
    from onnxruntime.quantization.calibrate import HistogramCollector

    return HistogramCollector


def abs_histogram(arrays: Sequence[np.ndarray], edges: np.ndarray) -> np.ndarray:
    """``np.histogram(|x|, bins=edges)[0]`` of the arrays together (values outside the edges
    dropped, the last bin closed), for nearly uniform ``edges``, without numpy's sort: the bin of
    each value is estimated from the first edge and the width, then moved by one where the
    estimate is off (the same correction numpy's uniform-bin path makes), so the counts are those
    of ``np.histogram`` with the same edges."""
    n = len(edges) - 1
    e = np.asarray(edges)
    lo, hi = e[0], e[-1]
    scale = np.float32(n / float(hi - lo)) if hi > lo else np.float32(0.0)
    counts = np.zeros(n, dtype=np.int64)
    for arr in arrays:
        x = np.abs(np.asarray(arr, dtype=e.dtype).reshape(-1))
        x = x[(x >= lo) & (x <= hi)]
        if x.size == 0:
            continue
        idx = ((x - lo) * scale).astype(np.intp)
        np.clip(idx, 0, n - 1, out=idx)
        idx -= x < e[idx]  # estimate one too high
        np.clip(idx, 0, n - 1, out=idx)
        idx += (x >= e[idx + 1]) & (idx < n - 1)  # one too low (the last bin keeps its right edge)
        counts += np.bincount(idx, minlength=n)[:n]
    return counts


class FastAbsHistogramCollector:
    """ONNX Runtime's ``HistogramCollector`` for symmetric percentile ranges (its
    ``collect_absolute_value``: a 2048-bin histogram of |x| per tensor, widened by whole bins as
    larger values come), with the same bins and counts, computed by :func:`abs_histogram` instead
    of ``np.histogram`` on explicit edges (a sort of every chunk of activations: most of the
    calibration pass's time, profiled in docs/quantization.md). Everything else is ORT's."""

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        base = _collector_base()

        class _Collector(base):  # type: ignore[misc, valid-type]
            def collect_absolute_value(self, name_to_arr: Dict[str, Any]) -> None:
                for tensor, data in name_to_arr.items():
                    arrays = list(data) if isinstance(data, (list, tuple)) else [data]
                    arrays = [np.asarray(a) for a in arrays if np.asarray(a).size > 0]
                    if not arrays:
                        continue
                    dtype = arrays[0].dtype
                    min_value = np.array(min(np.nanmin(a) for a in arrays), dtype=dtype)
                    max_value = np.array(max(np.nanmax(a) for a in arrays), dtype=dtype)
                    if tensor not in self.histogram_dict:  # the first chunk: exactly ORT's call
                        flat = np.absolute(np.concatenate([a.reshape(-1) for a in arrays]))
                        hist, edges = np.histogram(flat, bins=self.num_bins)
                        self.histogram_dict[tensor] = (hist, edges.astype(dtype), min_value, max_value)
                        continue
                    old_hist, edges, old_min, old_max = self.histogram_dict[tensor]
                    amax = max(float(np.nanmax(np.absolute(a))) for a in arrays)
                    if amax > edges[-1]:  # widen by whole bins, as ORT does
                        width = edges[1] - edges[0]
                        edges = np.hstack((edges, np.arange(edges[-1] + width, amax + width, width))).astype(
                            dtype
                        )
                    hist = abs_histogram(arrays, edges)
                    hist[: len(old_hist)] += old_hist
                    self.histogram_dict[tensor] = (
                        hist,
                        edges,
                        min(old_min, min_value),
                        max(old_max, max_value),
                    )

            def collect(self, name_to_arr: Dict[str, Any]) -> None:  # ORT's, without its print
                if self.method == "percentile" and self.symmetric:
                    return self.collect_absolute_value(name_to_arr)
                return base.collect(self, name_to_arr)

        return _Collector(*args, **kwargs)
