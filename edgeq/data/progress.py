"""A progress bar for loops over heightmaps (or a silent pass-through)."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from ..progress import Bar


@contextlib.contextmanager
def progress_bar(description: str, total: int, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """Yield ``advance(n)``; draws a bar on stderr while the block runs when ``enabled``."""
    with Bar(description, total, enabled) as bar:
        yield lambda n=1: bar.advance(n)
