"""Figures of a closed loop: decision rate, frame age, inter-decision jitter, dropped frames.

Per decision the loop records three times on its clock: the frame's capture stamp, when the
worker took the frame, and when the target was ready. From a window of recent decisions:

- ``decisions_per_s``: decisions over the window's span (first to last ready time);
- ``capacity_hz``: decisions per second of worker time (take -> ready): the rate the loop would
  reach if a new frame were always waiting (bounded by the camera rate otherwise);
- ``frame_age_ms``: capture -> target ready (what a controller acting on the target lags the
  world by), p50 / p90 / p99 / max; ``wait_ms``: capture -> taken by the worker;
- ``interval_ms``: time between consecutive targets, mean / std (the jitter) / p50 / p99;
- ``frames`` received, ``dropped`` (replaced by a newer frame before the worker took them).

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import collections
from typing import Any, Deque, Dict, List, Optional, Tuple

import numpy as np


def _pct(values: List[float]) -> Dict[str, float]:
    if not values:
        return {}
    a = np.asarray(values, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "mean": float(a.mean()),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(a.max()),
    }


class LoopStats:
    """Counts and a rolling window of (capture, taken, ready) times, in seconds."""

    def __init__(self, window: int = 1000) -> None:
        from .bounds import MAX_STATS_WINDOW, whole

        self.window = whole("stats_window", window, 1, MAX_STATS_WINDOW, "decisions")
        self.reset()

    def reset(self) -> None:
        self.frames = 0
        self.dropped = 0
        self.decisions = 0
        self.started_at: Optional[float] = None
        self._times: Deque[Tuple[float, float, float]] = collections.deque(maxlen=self.window)
        self._arrivals: Deque[float] = collections.deque(maxlen=self.window)

    def frame_arrived(self, now: float, replaced: bool) -> None:
        self.frames += 1
        self._arrivals.append(now)
        if replaced:
            self.dropped += 1

    def decided(self, stamp: float, taken: float, ready: float) -> None:
        self.decisions += 1
        self._times.append((stamp, taken, ready))

    def summary(self, stages: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
        """All figures as a plain dict (milliseconds and Hz); ``stages``: the runtime's stats."""
        t = list(self._times)
        out: Dict[str, Any] = {
            "decisions": self.decisions,
            "frames": self.frames,
            "dropped": self.dropped,
            "dropped_fraction": self.dropped / self.frames if self.frames else 0.0,
            "window": len(t),
        }
        ready = [r for _, _, r in t]
        if len(ready) >= 2 and ready[-1] > ready[0]:
            out["decisions_per_s"] = (len(ready) - 1) / (ready[-1] - ready[0])
        busy = sum(r - k for _, k, r in t)
        if busy > 0:
            out["capacity_hz"] = len(t) / busy
        arr = list(self._arrivals)
        if len(arr) >= 2 and arr[-1] > arr[0]:
            out["camera_hz"] = (len(arr) - 1) / (arr[-1] - arr[0])
        out["frame_age_ms"] = _pct([(r - s) * 1000.0 for s, _, r in t])
        out["wait_ms"] = _pct([(k - s) * 1000.0 for s, k, _ in t])
        out["work_ms"] = _pct([(r - k) * 1000.0 for _, k, r in t])
        gaps = [(b - a) * 1000.0 for a, b in zip(ready, ready[1:])]
        iv = _pct(gaps)
        if gaps:
            iv["std"] = float(np.std(gaps))
        out["interval_ms"] = iv
        if stages is not None:
            out["stages"] = stages
        return out


def format_summary(s: Dict[str, Any]) -> str:
    """A few lines for logs and the CLI."""

    def get(d: Dict[str, Any], key: str) -> str:
        v = d.get(key)
        return "-" if v is None else f"{v:.1f}"

    age, iv, wait = s.get("frame_age_ms", {}), s.get("interval_ms", {}), s.get("wait_ms", {})
    lines = [
        f"decisions     {s['decisions']} ({get(s, 'decisions_per_s')}/s; capacity {get(s, 'capacity_hz')}/s "
        "of worker time)",
        f"frames        {s['frames']} received ({get(s, 'camera_hz')} Hz), {s['dropped']} dropped "
        f"({100.0 * s['dropped_fraction']:.1f} %)",
        f"frame age     p50 {get(age, 'p50')} ms, p90 {get(age, 'p90')}, p99 {get(age, 'p99')}, max "
        f"{get(age, 'max')} (capture -> target ready; waiting p50 {get(wait, 'p50')} ms)",
        f"interval      mean {get(iv, 'mean')} ms, std {get(iv, 'std')} (jitter), p50 {get(iv, 'p50')}, p99 "
        f"{get(iv, 'p99')}",
    ]
    stages = s.get("stages") or {}
    if stages:
        lines.append(f"{'stage':<12}{'mean':>8}{'p50':>8}{'p90':>8}{'p99':>8}  ms")
        for name, st in stages.items():
            lines.append(
                f"{name:<12}{st['mean_ms']:8.2f}{st['p50_ms']:8.2f}{st['p90_ms']:8.2f}{st['p99_ms']:8.2f}"
            )
    return "\n".join(lines)
