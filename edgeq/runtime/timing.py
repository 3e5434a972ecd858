"""Rolling per-stage step timings of the runtime (preprocess, inference, postprocess, total).

Each stage keeps its last ``window`` durations (default 1000 steps), so the figures describe the
recent behaviour of a long-running robot loop, not its warm-up. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import collections
import os
import threading
from dataclasses import dataclass
from typing import Deque, Dict, List, Optional, Tuple

import numpy as np

#: ``refine``: the float twin's pass on the re-scored rotations (refined INT8 steps only).
STAGES: Tuple[str, ...] = ("preprocess", "inference", "refine", "postprocess", "total")


def available_cores() -> int:
    """Cores this process may run on (``os.sched_getaffinity``; ``os.cpu_count()`` where absent).

    The backends' default thread count: a robot computer often pins the policy to a subset of
    cores (taskset, cgroups), and more threads than those cores only queue behind each other.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class StageStats:
    """Milliseconds over the window, and the rate the mean allows."""

    count: int
    last: float
    mean: float
    p50: float
    p90: float
    p99: float

    @property
    def hz(self) -> float:
        return 1000.0 / self.mean if self.mean > 0 else float("inf")

    def to_dict(self) -> Dict[str, float]:
        return {
            "count": self.count,
            "last_ms": self.last,
            "mean_ms": self.mean,
            "p50_ms": self.p50,
            "p90_ms": self.p90,
            "p99_ms": self.p99,
            "hz": self.hz,
        }


class StepTimer:
    """Records durations per stage; ``summary()`` gives :class:`StageStats` per stage.

    Thread-safe: a closed loop records from its worker while the control thread reads the
    figures, so the windows are copied under a small lock of their own (never the step's)."""

    def __init__(self, window: int = 1000) -> None:
        self.window = int(window)
        self._ms: Dict[str, Deque[float]] = {s: collections.deque(maxlen=self.window) for s in STAGES}
        self._lock = threading.Lock()

    def record(self, pre: float, inference: float, post: float, refine: Optional[float] = None) -> None:
        """One step's stage durations in seconds (``refine``: None when the step had no float stage)."""
        with self._lock:
            stages = [
                ("preprocess", pre),
                ("inference", inference),
                ("postprocess", post),
                ("total", pre + inference + post + (refine or 0.0)),
            ]
            if refine is not None:
                stages.append(("refine", refine))
            for name, sec in stages:
                self._ms[name].append(sec * 1000.0)

    def reset(self) -> None:
        with self._lock:
            for d in self._ms.values():
                d.clear()

    def __len__(self) -> int:
        return len(self._ms["total"])

    def samples(self, stage: str) -> List[float]:
        with self._lock:
            return list(self._ms[stage])

    def summary(self) -> Dict[str, StageStats]:
        with self._lock:
            windows = {name: list(d) for name, d in self._ms.items()}
        out: Dict[str, StageStats] = {}
        for name in STAGES:
            d = windows[name]
            if not d:
                continue
            a = np.asarray(d, dtype=np.float64)
            p50, p90, p99 = np.percentile(a, [50, 90, 99])
            out[name] = StageStats(len(a), float(a[-1]), float(a.mean()), float(p50), float(p90), float(p99))
        return out

    def format(self) -> str:
        """A few lines for logs: per stage mean / p50 / p99 ms and Hz."""
        lines = [f"{'stage':<12}{'last':>8}{'mean':>8}{'p50':>8}{'p90':>8}{'p99':>8}{'Hz':>8}"]
        for name, s in self.summary().items():
            lines.append(
                f"{name:<12}{s.last:8.2f}{s.mean:8.2f}{s.p50:8.2f}{s.p90:8.2f}{s.p99:8.2f}{s.hz:8.1f}"
            )
        return "\n".join(lines)
