"""How long a bench run will take, said before its timed steps start.

Computed from one measured step per backend: after each backend's first step (which decides
slow or fast), every fast backend takes one more step, timed: the *probe*, which also counts as
its first warm-up step (with ``--warmup`` under 2 the first step is used instead, an upper bound:
it carries the start-up costs). Then

    seconds = sum over fast backends of probe x (warm-up steps left + steps x phases')
            + sum over slow backends of first step x (--steps-slow - 1)

where phases' is 1 quiet phase plus, with ``--load N``, a loaded phase whose steps are counted
``max(1, (threads + N) / usable cores)`` times as long (the backend's threads share the cores
with N CPU-bound competitors). Model preparation before and the ``--peers`` int8 peak after are
not counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Dict, List, Sequence

from .options import BenchOptions

LONG_S = 60.0  # an estimate above this is printed before the timed steps start


@dataclass(frozen=True)
class Estimate:
    seconds: float
    how: str  # one line: what it was computed from

    def line(self) -> str:
        m, s = divmod(int(round(self.seconds)), 60)
        return f"estimate: about {m} min {s:02d} s of timed steps ({self.how})"

    def to_dict(self) -> Dict[str, Any]:
        return {"seconds": self.seconds, "how": self.how}


def loaded_factor(threads: int, competitors: int, usable_cores: int) -> float:
    """How much longer a loaded step is estimated to take than a quiet one (fair share of the cores)."""
    if competitors <= 0:
        return 1.0
    return max(1.0, (max(threads, 1) + competitors) / max(usable_cores, 1))


@dataclass(frozen=True)
class FirstSteps:
    """The steps measured before the timed ones, seconds: the probe step of each fast backend
    (``probed``; else its first step), and the first step of each slow one."""

    fast_s: Sequence[float]
    slow_s: Sequence[float]
    probed: bool


def estimate(first: FirstSteps, options: BenchOptions, threads: int, usable_cores: int) -> Estimate:
    """The duration of the timed part of a run (module docstring) from its ``first`` steps and its
    :class:`BenchOptions` (``warmup``, ``steps``, ``steps_slow``, ``load``),
    with the backends' ``threads`` sharing ``usable_cores`` with the competitors."""
    steps, steps_slow, competitors = options.steps, options.steps_slow, int(options.load or 0)
    warmup_left = max(0, options.warmup - 2) if first.probed else 0
    factor = loaded_factor(threads, competitors, usable_cores)
    per_fast = warmup_left + steps * (1.0 + (factor if competitors > 0 else 0.0))
    seconds = sum(t * per_fast for t in first.fast_s) + sum(t * max(steps_slow - 1, 0) for t in first.slow_s)
    what = "a probe step" if first.probed else "the first step"
    parts = [
        f"{what} of each of {len(first.fast_s)} fast backend(s) x ({warmup_left} warm-up + {steps} steps"
    ]
    if competitors > 0:
        parts.append(
            f" + {steps} loaded steps at {factor:.2f}x: {threads} threads and {competitors} "
            f"competitor(s) on {usable_cores} cores"
        )
    parts.append(")")
    if first.slow_s:
        parts.append(f" + {len(first.slow_s)} slow backend(s) x {max(steps_slow - 1, 0)} more steps")
    return Estimate(seconds, "".join(parts))


def probe(
    entries: List[Any], scenes: List[Any], options: BenchOptions, threads: int, usable_cores: int
) -> Estimate:
    """The duration of the timed steps to come for ``edgeq.bench.run.Entry`` objects (module
    docstring): with ``options.warmup`` >= 2 each fast entry takes its second step here, timed, as
    its first warm-up step."""
    probed = options.warmup >= 2
    fast: List[float] = []
    for e in entries:
        if e.slow:
            continue
        if probed:
            t0 = time.perf_counter()
            e.runtime.step(*scenes[e.next_scene % len(scenes)], previous=None)
            fast.append(time.perf_counter() - t0)
        else:
            fast.append(e.first_s)
    first = FirstSteps(fast, [e.first_s for e in entries if e.slow], probed)
    return estimate(first, options, threads, usable_cores)
