"""Small statistics for fidelity reports: Wilson intervals, bootstrap intervals, margin bins."""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Sequence, Tuple

import numpy as np

#: fp32 margin bins (share of the Q range): near-ties first, clear decisions last.
MARGIN_BINS: Tuple[float, ...] = (0.0, 0.0025, 0.005, 0.01, 0.02, 0.05, math.inf)


def wilson(successes: int, n: int, z: float = 1.959964) -> Tuple[float, float]:
    """95 % Wilson score interval of a proportion (exact at the ends, unlike the normal one)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_ci(
    x: np.ndarray, stat: Callable[[np.ndarray], float], reps: int = 1000, seed: int = 0
) -> Tuple[float, float]:
    """95 % percentile-bootstrap interval of ``stat(x)``."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        v = stat(x) if len(x) else 0.0
        return (v, v)
    rng = np.random.default_rng(seed)
    vals = [stat(x[rng.integers(0, len(x), len(x))]) for _ in range(reps)]
    return (float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5)))


def bin_label(lo: float, hi: float) -> str:
    return f">= {100 * lo:g}%" if math.isinf(hi) else f"{100 * lo:g}-{100 * hi:g}%"


def margin_table(
    margins: np.ndarray,
    top1: np.ndarray,
    near: np.ndarray,
    regret: np.ndarray,
    edges: Sequence[float] = MARGIN_BINS,
) -> List[Dict[str, Any]]:
    """Per fp32-margin bin: number of states, top-1 and near agreement, mean regret."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (margins >= lo) & (margins < hi)
        n = int(m.sum())
        rows.append(
            {
                "bin": bin_label(lo, hi),
                "lo": lo,
                "hi": hi if not math.isinf(hi) else None,
                "n": n,
                "top1": float(top1[m].mean()) if n else 0.0,
                "near": float(near[m].mean()) if n else 0.0,
                "regret_mean": float(regret[m].mean()) if n else 0.0,
            }
        )
    return rows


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
