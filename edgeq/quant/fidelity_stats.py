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
