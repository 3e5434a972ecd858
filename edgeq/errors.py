"""User-facing errors.

Every problem caused by the user's input (a bad value, a missing file, a model without a spec)
raises :class:`EdgeqError` with a one-line message that names the bad value and what is accepted.
The CLI prints that line and exits with status 2; library users catch it like a ``ValueError``.
A message is one line whatever it quotes (:func:`one_line`): a file name holding a newline or
another control character is shown escaped, the bytes of a name that are not UTF-8 as ``\\xff``.
"""

from __future__ import annotations

import codecs
import difflib
import os
from typing import Iterable, Tuple, Union

#: The error handler the CLI prints with (:func:`edgeq.cli.guard.begin`): a file name's bytes
#: that are not UTF-8 are printed as ``\\xff``, as an error line shows them, never a traceback
#: (a UTF-8 locale's stdout refuses them: ``UnicodeEncodeError``).
NAME_ERRORS = "edgeq-names"


def _names(error: UnicodeError) -> Tuple[str, int]:
    if not isinstance(error, UnicodeEncodeError):
        raise error
    bad = error.object[error.start : error.end]
    shown = "".join(
        f"\\x{ord(c) - 0xDC00:02x}" if 0xDC80 <= ord(c) <= 0xDCFF else c.encode("unicode_escape").decode()
        for c in bad
    )
    return shown, error.end


codecs.register_error(NAME_ERRORS, _names)


def one_line(text: str) -> str:
    """``text`` with every character that is not printable (newline, carriage return, tab, escape
    codes) written as its Python escape, and the bytes of a file name that are not UTF-8 (the
    surrogate escapes :func:`os.fsdecode` makes) as ``\\xff``: one line a terminal shows as it is."""
    try:
        text = os.fsencode(text).decode("utf-8", "backslashreplace")
    except (UnicodeError, ValueError):  # a lone surrogate that is no escaped byte
        pass
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class EdgeqError(ValueError):
    """A one-line, user-facing error (bad input, unusable file, missing optional library).

    A message about an argument names the library's parameter, never a CLI flag: ``images=0``, or
    ``heldout`` alone; ``params`` lists the parameters it names, and the CLI prints each as the flag
    of its command that sets it (``--images 0``, ``--heldout``; ``name=True`` / ``name=False`` as a
    switch's on / off flag; :func:`edgeq.cli.common.cli_message`).
    """

    def __init__(self, *args: object, params: Iterable[str] = ()) -> None:
        if len(args) == 1 and isinstance(args[0], str):
            args = (one_line(args[0]),)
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
