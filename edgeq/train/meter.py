"""What a running training shows: a rich progress bar and per-phase timings."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from typing import DefaultDict, Iterator

import numpy as np

from ..progress import Bar


class Clock:
    """Wall time per phase of the iteration (reported in progress.log as ms per iteration)."""

    def __init__(self) -> None:
        self.total: DefaultDict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        yield
        self.total[name] += time.perf_counter() - t

    def summary(self, iterations: int) -> str:
        return " ".join(f"{k} {1000 * v / max(iterations, 1):.0f}" for k, v in self.total.items())


class ProgressBar:
    """The training bar with running grasp / push success (silent when disabled)."""

    def __init__(self, enabled: bool, start: int, total: int) -> None:
        self.bar = Bar("train", total, enabled, completed=start)

    def advance(self, grasp: float, push: float, eps: float, loss: float) -> None:
        g = "-" if np.isnan(grasp) else f"{100 * grasp:.0f}%"
        s = "-" if np.isnan(push) else f"{100 * push:.0f}%"
        self.bar.advance(1, f"grasp {g} push {s} eps {eps:.2f} loss {loss:.3f}")

    def close(self) -> None:
        self.bar.close()
