"""User-facing errors.

Every problem caused by the user's input (a bad value, a missing file, a model without a spec)
raises :class:`EdgeqError` with a one-line message that names the bad value and what is accepted.
The CLI prints that line and exits with status 2; library users catch it like a ``ValueError``.
"""

from __future__ import annotations

import difflib
from typing import Iterable, Union


class EdgeqError(ValueError):
    """A one-line, user-facing error (bad input, unusable file, missing optional library).

    A message about an argument names the library's parameter, never a CLI flag: ``images=0``, or
    ``heldout`` alone; ``params`` lists the parameters it names, and the CLI prints each as the flag
    of its command that sets it (``--images 0``, ``--heldout``; ``name=True`` / ``name=False`` as a
    switch's on / off flag; :func:`edgeq.cli.common.cli_message`).
    """

    def __init__(self, *args: object, params: Iterable[str] = ()) -> None:
        super().__init__(*args)
        self.params = tuple(params)


class MissingDependency(EdgeqError):
    """An optional library is not installed; the message names the install command."""

    def __init__(self, library: str, extra: str, purpose: str = "", params: Iterable[str] = ()) -> None:
        what = f" (needed for {purpose})" if purpose else ""
        super().__init__(
            f"{library} is not installed{what}; install it with: pip install 'edgeq[{extra}]'", params=params
        )
        self.library = library
        self.extra = extra


def choice_error(kind: str, value: object, valid: Iterable[str]) -> EdgeqError:
    """Error for a value outside a fixed set, with a did-you-mean when one is close."""
    valid = list(valid)
    close = difflib.get_close_matches(str(value), valid, n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return EdgeqError(f"unknown {kind} '{value}'{hint} valid: {', '.join(valid)}")


def first_line(error: Union[BaseException, str], limit: int = 200, lines: int = 1) -> str:
    """The first ``lines`` non-empty lines of a library's error message, joined, at most ``limit`` chars.

    Why: library errors (ONNX Runtime, torch, TensorRT) run to pages; an EdgeqError quotes only
    their opening. An empty message gives the exception's type name (or "no details" for a
    string), never an IndexError.
    """
    text = [x.strip() for x in str(error).splitlines() if x.strip()][: max(lines, 1)]
    if not text:
        return type(error).__name__ if isinstance(error, BaseException) else "no details"
    return " ".join(text)[:limit]
