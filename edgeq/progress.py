"""One progress display for every long loop (calibration, evaluation, training, benchmarks).

On stderr, two ways:

- a terminal: a rich bar (``label  ━━━━  done/total  elapsed  remaining  text``);
- not a terminal (a CI log, ``nohup``, a pipe): plain lines ``label: 120/1000 (12%), 3.2/s,
  elapsed 0:37, ETA 4:35``, one when the stage starts, then at most one every :data:`EVERY_S`
  seconds (``EDGEQ_PROGRESS_EVERY`` overrides it), and one when it ends. A log therefore always
  shows which stage is running and how far it has got, never a bar that appears at the end.

``--no-progress`` (every command has it) turns both off for the whole run through
:func:`set_enabled`. :func:`console` is the rich console for tables: in a log it is wide enough
that no table is cut at 80 columns. rich comes with the CLI's typer; it is imported only when a
bar or table is shown. Python 3.8 syntax (the robot commands use it).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Any, Callable, Iterator, Optional, TextIO

from .errors import MissingDependency

#: Seconds between two plain progress lines at most once (not a terminal).
EVERY_S = 5.0
#: Width of a table printed where no terminal says how wide it may be (a log): nothing is cut.
LOG_WIDTH = 1000

_state = {"enabled": True}


def set_enabled(on: bool) -> None:
    """Turn every progress display of this process on or off (``--progress/--no-progress``)."""
    _state["enabled"] = bool(on)


def enabled() -> bool:
    """Whether progress is shown (the command's ``--progress/--no-progress``; on by default)."""
    return bool(_state["enabled"])


def is_terminal(stream: Optional[TextIO] = None) -> bool:
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def every_s() -> float:
    """:data:`EVERY_S`, or ``EDGEQ_PROGRESS_EVERY`` seconds when that is a number >= 0."""
    text = os.environ.get("EDGEQ_PROGRESS_EVERY", "")
    try:
        value = float(text)
    except ValueError:
        return EVERY_S
    return value if value >= 0 else EVERY_S


def clock(seconds: float) -> str:
    """``1:02:03`` / ``4:05``: a duration as a log line gives it."""
    s = int(max(0.0, seconds) + 0.5)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def console(stderr: bool = False) -> Any:
    """A rich Console: the terminal's width in a terminal, :data:`LOG_WIDTH` otherwise (no cut tables)."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    return Console(stderr=stderr, width=None if is_terminal(stream) else LOG_WIDTH)


class _Plain:
    """Plain progress lines for a log: start, at most one per ``every`` seconds, end."""

    def __init__(self, label: str, total: int, completed: int, every: float, stream: TextIO) -> None:
        self.label, self.total, self.done, self.start_done = (
            label.strip(),
            int(total),
            int(completed),
            int(completed),
        )
        self.every, self.stream = every, stream
        self.t0 = time.monotonic()
        self.last_print = self.t0
        self.text: Optional[str] = None
        self._printed_done = -1
        self._print(f"{self.label}: started, {self.done}/{self.total}")

    def _print(self, line: str) -> None:
        print(line, file=self.stream, flush=True)

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        pct = f" ({100.0 * self.done / self.total:.0f}%)" if self.total > 0 else ""
        new = self.done - self.start_done
        rate = new / elapsed if elapsed > 0 else 0.0
        rate_text = f"{rate:.3g}/s" if rate >= 1 or rate == 0 else f"{1.0 / rate:.3g} s each"
        left = self.total - self.done
        eta = clock(left / rate) if rate > 0 and left > 0 else "-" if left > 0 else "0:00"
        extra = f", {self.text}" if self.text else ""
        return (
            f"{self.label}: {self.done}/{self.total}{pct}, {rate_text}, elapsed {clock(elapsed)}, "
            f"ETA {eta}{extra}"
        )

    def advance(self, n: int, text: Optional[str]) -> None:
        self.done += int(n)
        if text is not None:
            self.text = text
        now = time.monotonic()
        if now - self.last_print >= self.every:
            self.last_print = now
            self._printed_done = self.done
            self._print(self.line())

    def close(self) -> None:
        if self._printed_done != self.done or self.done == self.start_done:
            self._print(self.line().replace(", ETA 0:00", ", done"))


class Bar:
    """``advance(n, text)`` moves it; a rich bar in a terminal, plain lines otherwise (see the module doc)."""

    def __init__(
        self,
        label: str,
        total: int,
        enabled: bool = True,
        completed: int = 0,
        stream: Optional[TextIO] = None,
    ) -> None:
        self._p: Optional[Any] = None
        self._plain: Optional[_Plain] = None
        if not enabled or not _state["enabled"]:
            return
        out = sys.stderr if stream is None else stream
        if not is_terminal(out):
            self._plain = _Plain(label, total, completed, every_s(), out)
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
            raise MissingDependency(
                "rich", "tools", "the bars of long stages; or give progress=False", params=("progress",)
            ) from None
        self._p = Progress(
            TextColumn(label),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.description}"),
            console=Console(file=out),
            transient=False,
        )
        self._task = self._p.add_task("", total=total, completed=completed)
        self._p.start()

    def advance(self, n: int = 1, text: Optional[str] = None) -> None:
        if self._plain is not None:
            self._plain.advance(n, text)
        elif self._p is not None:
            if text is None:
                self._p.advance(self._task, n)
            else:
                self._p.update(self._task, advance=n, description=text)

    def close(self) -> None:
        if self._plain is not None:
            self._plain.close()
            self._plain = None
        if self._p is not None:
            self._p.stop()
            self._p = None

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@contextlib.contextmanager
def progress_bar(description: str, total: int, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """Yield ``advance(n)``; shows a :class:`Bar` on stderr while the block runs when ``enabled``."""
    with Bar(description, total, enabled) as bar:
        yield lambda n=1: bar.advance(n)


def note(text: str) -> None:
    """One line on stderr (a stage starting, a default taken): the log's account of what ran."""
    print(text, file=sys.stderr, flush=True)
