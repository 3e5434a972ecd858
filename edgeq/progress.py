"""One progress bar for every long loop (calibration, evaluation, training, benchmarks).

A rich bar on stderr, or nothing when disabled (tests, logs). rich comes with the CLI's typer;
it is imported only when a bar is actually shown.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator, Optional

from .errors import MissingDependency


class Bar:
    """``label  ━━━━  done/total  elapsed  remaining  text``; ``advance(n, text)`` moves it."""

    def __init__(self, label: str, total: int, enabled: bool = True, completed: int = 0) -> None:
        self._p: Optional[Any] = None
        if not enabled:
            return
        try:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
        except ImportError:
            raise MissingDependency("rich", "tools", "progress bars; or turn progress off") from None
        self._p = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                           TimeRemainingColumn(), TextColumn("{task.description}"),
                           console=Console(stderr=True), transient=False)
        self._task = self._p.add_task("", total=total, completed=completed)
        self._p.start()

    def advance(self, n: int = 1, text: Optional[str] = None) -> None:
        if self._p is not None:
            if text is None:
                self._p.advance(self._task, n)
            else:
                self._p.update(self._task, advance=n, description=text)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@contextlib.contextmanager
def progress_bar(description: str, total: int, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """Yield ``advance(n)``; draws a :class:`Bar` on stderr while the block runs when ``enabled``."""
    with Bar(description, total, enabled) as bar:
        yield lambda n=1: bar.advance(n)
