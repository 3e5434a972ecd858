"""Figures that survive a noisy machine: robust summaries, per-round ratios, the load beside them.

A benchmark on a shared computer measures the machine as much as the code. This module keeps the
two apart: per backend the median, p90, p99, min and IQR of its step times; between backends the
ratio of their medians *in each round* (backends interleaved, so both saw the same load), with
the spread of those ratios; and the machine's load (``os.getloadavg``, CPU, cores, threads) in
every report, with a warning when it says the figures are not quiet-machine figures.
"""

from __future__ import annotations

import os
import platform
import resource
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ..runtime.timing import available_cores

QUIET_LOAD_PER_CORE = 0.25  # 1-min load average per usable core above which figures are "not quiet"


@dataclass(frozen=True)
class Summary:
    """Robust statistics of a list of milliseconds."""

    n: int
    median: float
    p90: float
    p99: float
    min: float
    iqr: float

    @classmethod
    def of(cls, ms: Sequence[float]) -> Summary:
        a = np.asarray(ms, dtype=np.float64)
        if a.size == 0:
            return cls(0, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"))
        p25, p50, p75, p90, p99 = np.percentile(a, [25, 50, 75, 90, 99])
        return cls(int(a.size), float(p50), float(p90), float(p99), float(a.min()), float(p75 - p25))

    @property
    def tail(self) -> float:
        """p99 / p50: how much worse the rare slow step is than the typical one."""
        return self.p99 / self.median if self.median > 0 else float("nan")


def ratio_spread(per_round: Sequence[float]) -> Dict[str, float]:
    """Median, p25, p75, min and max of per-round ratios (``n`` rounds)."""
    a = np.asarray([r for r in per_round if np.isfinite(r)], dtype=np.float64)
    if a.size == 0:
        return {
            "n": 0,
            "median": float("nan"),
            "p25": float("nan"),
            "p75": float("nan"),
            "min": float("nan"),
            "max": float("nan"),
        }
    p25, p50, p75 = np.percentile(a, [25, 50, 75])
    return {
        "n": int(a.size),
        "median": float(p50),
        "p25": float(p25),
        "p75": float(p75),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def cpu_model() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        return cpu


def load_now() -> List[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # not on this platform
        return []


def machine_info(threads: Optional[int] = None) -> Dict[str, Any]:
    """CPU, cores (all / usable by this process), threads the backends use, load at the start."""
    from ..version import __version__

    cores = available_cores()
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": cores,
        "threads": threads if threads is not None else cores,
        "python": platform.python_version(),
        "edgeq": __version__,
        "load_start": load_now(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def load_verdict(machine: Dict[str, Any], competitors: int = 0) -> Optional[str]:
    """A warning line when the 1-min load (minus our own competitors) says the figures are not quiet."""
    loads = [v for v in (machine.get("load_start"), machine.get("load_end")) if v]
    if not loads:
        return None
    worst = max(v[0] for v in loads)
    cores = int(machine.get("usable_cores") or machine.get("cores") or 1)
    # the benchmark itself keeps ~1 core busy, and --load N adds N competitors during its rounds
    other = worst - 1.0 - competitors
    if other > QUIET_LOAD_PER_CORE * cores:
        return (
            f"WARNING: load average {worst:.2f} on {cores} cores (other work ~{other:.1f} cores): "
            f"these are figures of a busy machine, not its quiet figures; compare ratios, not ms"
        )
    return None


def rss_mb() -> float:
    """Resident set size of this process now, MB (``/proc/self/statm``; peak RSS where absent)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
