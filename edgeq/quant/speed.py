"""Rough speed figures for quantization reports: the same batch through several files, interleaved.

Interleaving (A, B, C, A, B, C, ...) and taking medians keeps a busy machine's drift out of the
ratios; the 1-minute load average is recorded with every figure (figures taken at a load above
~1.5 on a small machine are not the machine's figures). Not a benchmark: ``edgeq bench`` is.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple, Union

import numpy as np


def interleaved_ms(
    models: Sequence[Tuple[str, Union[str, Path], str]],
    batch: np.ndarray,
    rounds: int = 7,
    threads: Union[int, None] = None,
) -> Dict[str, Any]:
    """Median ms of one ``batch`` call per (label, model, backend), keyed ``"label [backend]"``."""
    from ..runtime.backends import open_backend
    from ..runtime.backends.base import q_maps

    sides: List[Any] = [open_backend(backend, path, threads)[0] for _, path, backend in models]
    times: List[List[float]] = [[] for _ in sides]
    try:
        for b in sides:  # warm-up
            q_maps(b, batch)
        load0 = os.getloadavg()[0]
        for _ in range(rounds):
            for i, b in enumerate(sides):
                t0 = time.perf_counter()
                q_maps(b, batch)
                times[i].append(1000 * (time.perf_counter() - t0))
        load1 = os.getloadavg()[0]
    finally:
        for b in sides:
            b.close()
    return {
        "ms": {f"{label} [{be}]": float(np.median(t)) for (label, _, be), t in zip(models, times)},
        "load_1min": [round(load0, 2), round(load1, 2)],
        "rounds": rounds,
        "under_load": max(load0, load1) > 1.5,
    }
