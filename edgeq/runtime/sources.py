"""Frame sources for :class:`edgeq.ClosedLoop` that behave like a camera running at a fixed rate.

:class:`PacedSource` turns any "make frame ``i`` captured at time ``t``" function into a camera
at ``hz``: each call sleeps until the next tick and returns that tick's frame, stamped with the
tick time. A tick missed because the caller was late is skipped (a camera does not wait for its
reader) and counted in ``skipped``. :func:`replay` plays a sequence of heightmaps (a VPG log or
``.npz`` folder opened with ``edgeq.data.open_source``) as such a camera, looping at the end.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional, Sequence

from ..errors import EdgeqError


class PacedSource:
    """A callable camera at ``hz``: ``source()`` -> ``make(tick, stamp)``, or None after ``limit`` ticks."""

    def __init__(
        self,
        make: Callable[[int, float], Any],
        hz: float,
        limit: Optional[int] = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not isinstance(hz, (int, float)) or isinstance(hz, bool) or not 0 < hz <= 10000:
            raise EdgeqError(f"camera rate {hz!r} Hz is not accepted; expected a number in (0, 10000]")
        if limit is not None and limit < 0:
            raise EdgeqError(f"frame limit {limit!r} is not accepted; expected >= 0 or None")
        self.make, self.hz, self.limit, self.clock = make, float(hz), limit, clock
        self.t0: Optional[float] = None  # time of tick 0, set by the first call
        self.skipped = 0
        self._next = 0

    def __call__(self) -> Any:
        now = self.clock()
        if self.t0 is None:
            self.t0 = now
        tick = max(self._next, int(math.ceil((now - self.t0) * self.hz - 1e-9)))
        if self.limit is not None and tick >= self.limit:
            return None
        due = self.t0 + tick / self.hz
        if due > now:
            time.sleep(due - now)
        self.skipped += tick - self._next
        self._next = tick + 1
        return self.make(tick, due)


def replay(frames: Sequence[Any], hz: float, loop: bool = True, limit: Optional[int] = None) -> PacedSource:
    """Heightmaps ``frames[i] = (color, depth)`` as a camera at ``hz``; ``loop``: start again at the end."""
    n = len(frames)
    if n == 0:
        raise EdgeqError("replay needs at least one heightmap; the sequence is empty")
    if not loop:
        limit = n if limit is None else min(limit, n)

    def make(tick: int, stamp: float) -> Any:
        color, depth = frames[tick % n]
        return color, depth, stamp

    return PacedSource(make, hz, limit)


def run_replay(
    runtime: Any,
    frames: Sequence[Any],
    hz: float,
    seconds: float,
    warmup: int = 3,
    progress: Optional[Callable[[float], None]] = None,
    **loop_options: Any,
) -> Any:
    """A :class:`~edgeq.runtime.closed_loop.ClosedLoop` on ``frames`` replayed at ``hz`` for ``seconds``.

    ``warmup`` steps on the first frame run first, outside the figures (a backend's first calls
    are slow). Returns the stopped loop: ``stats_dict()``, ``stats_text()``, ``latest()``.
    """
    from .closed_loop import ClosedLoop

    if not seconds > 0:
        raise EdgeqError(f"seconds {seconds!r} is not accepted; expected > 0")
    if len(frames) == 0:
        raise EdgeqError("replay needs at least one heightmap; the sequence is empty")
    color, depth = frames[0]
    for _ in range(max(0, int(warmup))):
        runtime.step(color, depth, previous=None)
    runtime.reset_stats()
    loop = ClosedLoop(runtime, replay(frames, hz), **loop_options)
    with loop:
        begin = time.perf_counter()
        while time.perf_counter() - begin < seconds and loop.running:
            loop.wait(timeout=0.25)
            if progress is not None:
                progress(time.perf_counter() - begin)
    return loop
