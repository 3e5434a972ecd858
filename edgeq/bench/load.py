"""CPU-bound competitor processes for ``edgeq bench --load N``: a robot computer is never idle.

Each competitor is a separate Python process spinning on integer arithmetic (one core's worth of
demand, like a camera driver or a controller that never sleeps). They are bounded three ways:
a deadline they check themselves, ``PR_SET_PDEATHSIG`` (Linux: the kernel kills them when the
benchmark dies, even while stopped) and a parent-pid check; :class:`Competitors` also stops them
on exit. Between loaded rounds they are paused with ``SIGSTOP`` and resumed with ``SIGCONT``,
so quiet and loaded rounds can alternate without re-spawning.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any, List, Optional

_CHILD = r"""
import os, sys, time
parent, deadline = int(sys.argv[1]), float(sys.argv[2])
x = 0
while time.time() < deadline and os.getppid() == parent:
    for i in range(200000):
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF
"""


def _die_with_parent() -> None:
    """In the child, before exec: SIGKILL when the parent dies (Linux ``PR_SET_PDEATHSIG``).

    Set before exec, not in the child's Python code: the child is stopped right after it is
    spawned, possibly before its interpreter has started.
    """
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the deadline and the parent-pid check remain


class Competitors:
    """``N`` CPU-bound processes, paused until :meth:`resume`; a context manager that ends them."""

    def __init__(self, n: int, max_seconds: float = 3600.0) -> None:
        self.n = int(n)
        self.max_seconds = float(max_seconds)
        self.procs: List[subprocess.Popen] = []  # type: ignore[type-arg]
        self.running = False

    def __enter__(self) -> Competitors:
        deadline = time.time() + self.max_seconds
        for _ in range(self.n):
            p = subprocess.Popen(
                [sys.executable, "-c", _CHILD, str(os.getpid()), str(deadline)],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            )
            self.procs.append(p)
        self.pause()
        return self

    def _signal(self, sig: int) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.kill(p.pid, sig)
                except ProcessLookupError:
                    pass

    def pause(self) -> None:
        self._signal(signal.SIGSTOP)
        self.running = False

    def resume(self, settle_s: float = 0.05) -> None:
        """Let them run, and give the scheduler a moment to spread them over the cores."""
        self._signal(signal.SIGCONT)
        self.running = True
        if self.procs and settle_s > 0:
            time.sleep(settle_s)

    def alive(self) -> int:
        return sum(p.poll() is None for p in self.procs)

    def __exit__(self, *exc: Any) -> None:
        self._signal(signal.SIGKILL)
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self.procs = []


def competitor_count(value: Optional[int]) -> int:
    from ..errors import EdgeqError

    if value is None:
        return 0
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 64:
        raise EdgeqError(f"load {value!r} is not accepted; expected 0..64 competitor processes")
    return value
