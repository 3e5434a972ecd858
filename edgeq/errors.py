"""User-facing errors.

Every problem caused by the user's input (a bad value, a missing file, a model without a spec)
raises :class:`EdgeqError` with a one-line message that names the bad value and what is accepted.
The CLI prints that line and exits with status 2; library users catch it like a ``ValueError``.
"""

from __future__ import annotations

import difflib
from typing import Iterable


class EdgeqError(ValueError):
    """A one-line, user-facing error (bad input, unusable file, missing optional library)."""


class MissingDependency(EdgeqError):
    """An optional library is not installed; the message names the install command."""

    def __init__(self, library: str, extra: str, purpose: str = "") -> None:
        what = f" (needed for {purpose})" if purpose else ""
        super().__init__(
            f"{library} is not installed{what}; install it with: pip install 'edgeq[{extra}]'"
        )
        self.library = library
        self.extra = extra


def choice_error(kind: str, value: object, valid: Iterable[str]) -> EdgeqError:
    """Error for a value outside a fixed set, with a did-you-mean when one is close."""
    valid = list(valid)
    close = difflib.get_close_matches(str(value), valid, n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return EdgeqError(f"unknown {kind} '{value}'{hint} valid: {', '.join(valid)}")
