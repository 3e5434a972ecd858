"""Refine modes as values: what a user asks for (:class:`Request`) and what runs (:class:`Mode`).

A mode carries its own label and JSON form; nothing parses a label back. Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Optional

from ...errors import EdgeqError

#: What ``Runtime(refine=...)`` / ``--refine`` accept besides a number of rotations.
WORDS = ("auto", "cells", "adaptive", "twin", "off")
KINDS = ("plain", "cells", "rotations", "twin")
MAX_DIGITS = 6


@dataclass(frozen=True)
class Request:
    """A user's refine choice: ``word`` in :data:`WORDS`, or ``"fixed"`` with ``k`` rotations."""

    word: str
    k: int = 0

    @property
    def forced(self) -> bool:
        """Whether the user named a path (anything but ``auto``)."""
        return self.word != "auto"

    def text(self) -> str:
        return str(self.k) if self.word == "fixed" else self.word


def parse_request(value: Any, num_rotations: int) -> Request:
    """``auto`` (the file's default, and with ``backend="auto"`` the faster exact path),
    ``cells`` (INT8 + float twin on the cells that can change the decision), ``adaptive``
    (INT8 + twin on the rotations within the file's rotation bound), ``twin`` (the fp32 twin
    alone), ``off`` / ``0`` (plain INT8) or ``k`` in ``1 .. K`` (INT8 + twin on the k best rotations)."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in WORDS:
            return Request(text)
        if 0 < len(text) <= MAX_DIGITS and text.isascii() and text.isdigit():
            value = int(text)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= num_rotations:
        shown = (
            repr(value)
            if not isinstance(value, str)
            else repr(value[:40] + ("..." if len(value) > 40 else ""))
        )
        raise EdgeqError(
            f"refine {shown} is not accepted; expected {', '.join(WORDS)} "
            f"or a number of rotations 0 .. {num_rotations}"
        )
    return Request("off") if value == 0 else Request("fixed", int(value))


@dataclass(frozen=True)
class Mode:
    """What a decision step runs.

    - ``plain``: INT8 decides alone;
    - ``cells``: INT8 on all rotations, the float twin on the cells under every heightmap pixel
      whose INT8 Q lies within ``bound`` of the INT8 best, in the ``cap`` best rotations;
    - ``rotations``: the float twin on whole rotations, the ``k`` best (``bound`` None) or those
      within ``bound`` of the best rotation's INT8 score (at most ``k``);
    - ``twin``: the fp32 twin alone on all rotations (exact by definition; no INT8 pass).
    """

    kind: str
    k: int = 0
    bound: Optional[float] = None
    cap: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise EdgeqError(f"refine mode {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.kind == "rotations" and (
            isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1
        ):
            raise EdgeqError(
                f"refine k {self.k!r} is not accepted; expected a whole number of rotations >= 1"
            )
        if self.bound is not None and not (
            isinstance(self.bound, float) and math.isfinite(self.bound) and self.bound >= 0
        ):
            raise EdgeqError(
                f"refine bound {self.bound!r} is not accepted; expected a finite Q difference >= 0"
            )
        if self.kind == "cells" and (self.bound is None or self.cap < 1):
            raise EdgeqError("the cells mode needs a bound and a rotation cap >= 1")

    @property
    def uses_int8(self) -> bool:
        return self.kind != "twin"

    @property
    def refines(self) -> bool:
        """Whether the float twin re-scores part of an INT8 step."""
        return self.kind in ("cells", "rotations")

    @property
    def adaptive(self) -> bool:
        return self.kind == "rotations" and self.bound is not None

    @property
    def label(self) -> str:
        """Short name, used as the row label of every fidelity and bench table."""
        if self.kind == "plain":
            return "int8"
        if self.kind == "twin":
            return "fp32 twin"
        if self.kind == "cells":
            return "cells"
        return "rotations adaptive" if self.adaptive else f"rotations k={self.k}"

    def describe(self) -> str:
        if self.kind == "plain":
            return "plain INT8"
        if self.kind == "twin":
            return "the fp32 twin alone (exact)"
        if self.kind == "cells":
            return (
                f"refined: the float twin re-scores the cells under pixels within {self.bound:.4g} Q of the "
                f"INT8 best (in the {self.cap} best rotations)"
            )
        if self.adaptive:
            return (
                f"refined: the float twin re-scores rotations within {self.bound:.4g} of the INT8 best "
                f"(at most {self.k})"
            )
        return f"refined: the float twin re-scores the {self.k} best rotations"

    def to_dict(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"kind": self.kind, "label": self.label}
        if self.kind == "rotations":
            out["k"] = self.k
        if self.bound is not None:
            out["bound"] = self.bound
        if self.kind == "cells":
            out["cap"] = self.cap
        return out


PLAIN = Mode("plain")
TWIN = Mode("twin")
