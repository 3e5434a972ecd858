"""Refine modes as values, and the one place a mode is decided.

A user's word is parsed once, where it enters (:func:`parse_request` -> :class:`Request`); what a
step runs is a :class:`Mode`, a value every layer passes. :func:`resolve` alone decides which mode
runs, from the request, the file (its precision and :class:`~.twin.RefineRecord`), the backend's
capabilities and the machine's measured path choice (:func:`.refiner.choose_path`), and returns
the mode with its reason, the sentence ``describe`` and the reports print. Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Optional

from ...errors import EdgeqError
from ..bounds import integer, quote
from .twin import NO_TWIN, PROPOSERS, no_twin

#: What ``Runtime(refine=...)`` / ``--refine`` accept besides a number of rotations.
WORDS = ("auto", "cells", "adaptive", "twin", "draft", "off")
KINDS = ("plain", "cells", "rotations", "twin")
MAX_DIGITS = 6
MAX_K = 64  # rotations any model may have (ModelSpec); the model's own K is checked by resolve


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


def parse_request(value: Any, num_rotations: Optional[int] = None) -> Request:
    """``auto`` (the file's default, and with ``backend="auto"`` the faster exact path),
    ``cells`` (INT8 + float twin on the cells that can change the decision), ``draft`` (the
    policy's draft file beside it proposes, its float cells decide: :func:`.twin.draft_of`), ``adaptive``
    (INT8 + twin on the rotations within the file's rotation bound), ``twin`` (the fp32 twin
    alone), ``off`` / ``0`` (plain INT8) or ``k`` in ``1 .. K`` (INT8 + twin on the k best
    rotations; ``num_rotations`` = K where the model is known, else :func:`resolve` checks it
    against the model). A :class:`Request` is returned as it is."""
    if isinstance(value, Request):
        return value
    top = MAX_K if num_rotations is None else int(num_rotations)
    n = integer(value)  # a Python or numpy integer
    if isinstance(value, str):
        text = value.strip().lower()
        if text in WORDS:
            return Request(text)
        if 0 < len(text) <= MAX_DIGITS and text.isascii() and text.isdigit():
            n = int(text)
    if n is None or not 0 <= n <= top:
        raise _refused(value, "K" if num_rotations is None else str(top))
    return Request("off") if n == 0 else Request("fixed", n)


def _refused(value: Any, top: str) -> EdgeqError:
    return EdgeqError(
        f"refine {quote(value)} is not accepted; expected {', '.join(WORDS)} or a number of "
        f"rotations 0 .. {top}"
    )


@dataclass(frozen=True)
class Mode:
    """What a decision step runs.

    - ``plain``: INT8 decides alone;
    - ``cells``: INT8 on all rotations, the float twin on the cells under every heightmap pixel
      whose INT8 Q lies within ``bound`` of the INT8 best, in the ``cap`` best rotations;
    - ``rotations``: the float twin on whole rotations, the ``k`` best (``bound`` None) or those
      within ``bound`` of the best rotation's INT8 score (at most ``k``);
    - ``twin``: the fp32 twin alone on all rotations (exact by definition; no INT8 pass).

    ``proposer``: what runs on all rotations (:data:`PROPOSERS`): the INT8 file, or a draft.
    """

    kind: str
    k: int = 0
    bound: Optional[float] = None
    cap: int = 0
    proposer: str = "int8"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise EdgeqError(f"refine mode {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.kind == "rotations" and (integer(self.k) or 0) < 1:
            raise EdgeqError(
                f"refine k {self.k!r} is not accepted; expected a whole number of rotations >= 1"
            )
        if self.bound is not None and not (isinstance(self.bound, float) and 0 <= self.bound < math.inf):
            raise EdgeqError(
                f"refine bound {self.bound!r} is not accepted; expected a finite Q difference >= 0"
            )
        if self.kind == "cells" and (self.bound is None or self.cap < 1):
            raise EdgeqError("the cells mode needs a bound and a rotation cap >= 1")
        if self.proposer not in PROPOSERS:
            raise EdgeqError(f"refine proposer {self.proposer!r} is not one of {', '.join(PROPOSERS)}")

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
    def draft(self) -> bool:
        return self.proposer == "draft" and self.kind != "twin"

    @property
    def label(self) -> str:
        """Short name, used as the row label of every fidelity and bench table (a draft's rows:
        ``draft`` for its cells rule, ``draft alone``, ``draft rotations ...``)."""
        if self.kind == "twin":
            return "fp32 twin"
        if self.kind == "plain":
            return "draft alone" if self.draft else "int8"
        if self.kind == "cells":
            return "draft" if self.draft else "cells"
        text = "rotations adaptive" if self.adaptive else f"rotations k={self.k}"
        return f"draft {text}" if self.draft else text

    def describe(self) -> str:
        who = "draft" if self.draft else "INT8"
        if self.kind == "plain":
            return "the draft alone (not exact)" if self.draft else "plain INT8"
        if self.kind == "twin":
            return "the fp32 twin alone (exact)"
        if self.kind == "cells":
            return (
                f"refined: the float twin re-scores the cells under pixels within {self.bound:.4g} Q of the "
                f"{who} best (in the {self.cap} best rotations)"
            )
        if self.adaptive:
            return (
                f"refined: the float twin re-scores rotations within {self.bound:.4g} of the {who} best "
                f"(at most {self.k})"
            )
        return f"refined: the float twin re-scores the {self.k} best rotations" + (
            " by draft score" if self.draft else ""
        )

    def to_dict(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"kind": self.kind, "label": self.label}
        if self.draft:
            out["proposer"] = self.proposer
        if self.kind == "rotations":
            out["k"] = self.k
        if self.bound is not None:
            out["bound"] = self.bound
        if self.kind == "cells":
            out["cap"] = self.cap
        return out


PLAIN = Mode("plain")
TWIN = Mode("twin")


@dataclass(frozen=True)
class ModelFile:
    """What :func:`resolve` needs of the model file: its name (for messages), rotations, precision."""

    name: str
    num_rotations: int
    precision: str = "fp32"
    draft: bool = False  # a draft's file: its refine record names the policy it proposes for

    @property
    def int8(self) -> bool:
        return self.precision.startswith("int8")

    @property
    def proposer(self) -> str:
        return "draft" if self.draft else "int8"

    @property
    def proposes(self) -> bool:
        """Whether a float twin can refine this file's steps (an INT8 file, or a draft)."""
        return self.int8 or self.draft


@dataclass(frozen=True)
class Capabilities:
    """What the float side can run: ``tensorrt`` (it runs on TensorRT), ``cells_engine`` (the cells
    graph's TensorRT engine lies beside the file) and ``engine_hint`` (how to build a missing one)."""

    tensorrt: bool = False
    cells_engine: bool = False
    engine_hint: str = ""


@dataclass(frozen=True)
class Resolution:
    """The mode a step runs and why; ``caveat``: the mode is not the one asked for (or the file's
    default), or runs somewhere other than expected, and the reason says so."""

    mode: Mode
    reason: str
    caveat: bool = False


def _rotations(record: Any, word: str, k: int, file: ModelFile) -> Mode:
    K = file.num_rotations
    if word == "adaptive":
        if record.bound is None:
            raise EdgeqError(
                f"'{file.name}' has no measured rotation bound (calibrated without held-out states); "
                "give refine=k"
            )
        return Mode(
            "rotations", k=min(record.max_rotations or K, K), bound=record.bound, proposer=file.proposer
        )
    return Mode("rotations", k=min(int(k), K), proposer=file.proposer)


def _file_mode(request: Request, record: Any, file: ModelFile) -> Resolution:
    """The mode ``request`` gives on an INT8 file with a float twin (before the backend's say)."""
    if request.word == "twin":
        return Resolution(TWIN, "refine=twin: the fp32 twin decides alone, as asked")
    word, k = request.word, request.k
    if word == "auto":  # a record's default word is one of the rules it holds
        word, k = record.default_word, record.default_k
    if word == "draft":  # on the draft's own file: its cells rule
        word = "cells"
    if word == "cells":
        c = record.cells
        if c is None:
            raise EdgeqError(
                f"'{file.name}' has no cells rule (its network's receptive field could not be derived, "
                "or it was calibrated by an older edgeq); use refine=adaptive or a number of rotations"
            )
        mode = Mode("cells", bound=c.bound, cap=min(c.cap, file.num_rotations), proposer=file.proposer)
        fitted = f" fitted on {c.states} held-out states" if c.states else ""
    else:
        mode = _rotations(record, word, k, file)
        fitted = (
            f" fitted on {record.bound_states} held-out states"
            if mode.adaptive and record.bound_states
            else ""
        )
    if request.word == "auto":
        return Resolution(mode, f"the file's rule{fitted}")
    return Resolution(mode, f"refine={request.text()}, as asked{(': the rule' + fitted) if fitted else ''}")


def resolve(
    request: Request,
    record: Any,
    file: ModelFile,
    backend: Capabilities = Capabilities(),
    measured: Optional[str] = None,
) -> Resolution:
    """The mode a step runs on ``file`` and why (module docstring). ``record``: the file's
    :class:`~.twin.RefineRecord` (None: it names no float twin); ``measured``: this machine's
    measured choice between the two exact paths, ``"refined"`` or ``"twin"`` (None: not measured;
    it only counts for ``auto``). A request the file cannot serve is a one-line error."""
    if request.word == "fixed" and request.k > file.num_rotations:
        raise _refused(request.k, str(file.num_rotations))
    if request.word == "draft" and not file.draft:
        raise EdgeqError(
            f"refine='draft' runs a policy's draft file (made by edgeq distill, then edgeq calibrate "
            f"--draft); '{file.name}' is not one"
        )
    if request.word == "off":
        if file.draft:
            return Resolution(Mode("plain", proposer="draft"), "refine=0: the draft alone, as asked")
        return Resolution(PLAIN, "refine=0: plain INT8, as asked" if file.int8 else "")
    if not file.proposes:
        if request.word == "auto":
            return Resolution(PLAIN, "")
        raise EdgeqError(
            f"refine={request.text()!r} re-scores an INT8 model with its float twin; "
            f"'{file.name}' is {file.precision}"
        )
    if record is None:
        if request.word == "auto":
            return Resolution(PLAIN, f"plain INT8: the file {NO_TWIN}", caveat=True)
        raise no_twin(file.name)
    res = _file_mode(request, record, file)
    if res.mode.kind == "cells" and backend.tensorrt and not backend.cells_engine:
        hint = backend.engine_hint or "no TensorRT engine of the cells graph beside the file"
        if request.word == "auto":  # whole rotations on the twin's engine instead
            word = "adaptive" if record.bound is not None else "fixed"
            mode = _rotations(record, word, record.default_k, file)
            why = "whole rotations on the twin's engine; refine='cells' runs the cells on the CPU"
            res = Resolution(mode, f"{hint}: {why}", True)
        else:
            res = Resolution(res.mode, f"{hint}: the cells run on the CPU (ONNX Runtime)", True)
    if measured == "twin" and request.word == "auto" and res.mode.refines:
        return Resolution(TWIN, "measured on this machine: the fp32 twin alone is faster than refined INT8")
    return res
