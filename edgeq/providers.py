"""What the toolchain lends the runtime: functions the runtime calls without importing them.

The runtime imports nothing above it (docs/layout.md), yet two of its backends need toolchain
code: the torch rows read an edgeq checkpoint (:func:`edgeq.models.checkpoint.load`, torch), and
``torch2trt`` converts one (:func:`edgeq.export.torch2trt.convert`). Those modules register their
function here when they are imported (:func:`register`); the package top (``edgeq/__init__.py``)
adds a finder that imports the module that registers a role the first time the runtime asks for
it (:func:`get`). So ``edgeq.Runtime("m.pt")`` works without the runtime naming the toolchain,
and a runtime-only install (no torch) gets the finder's ImportError, which the backend table turns
into its install hint. A shared helper like :mod:`edgeq.errors`: no imports, Python 3.8 compatible.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List

#: The roles the runtime asks for: what the function does and the toolchain module that registers it.
ROLES: Dict[str, str] = {
    "checkpoint": "a reader of edgeq checkpoints and VPG snapshots (edgeq.models.checkpoint)",
    "torch2trt": "the torch2trt conversion of a checkpoint (edgeq.export.torch2trt)",
}

_REGISTERED: Dict[str, Callable[..., Any]] = {}
_FINDERS: List[Callable[[str], None]] = []


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"unknown provider role {role!r}; roles: {', '.join(ROLES)}")


def register(role: str, fn: Callable[..., Any]) -> None:
    """Make ``fn`` the function of ``role`` (a later registration replaces an earlier one)."""
    _check_role(role)
    if not callable(fn):
        raise TypeError(f"provider of {role!r} must be callable, got {type(fn).__name__}")
    _REGISTERED[role] = fn


def add_finder(finder: Callable[[str], None]) -> None:
    """``finder(role)`` imports whatever registers ``role`` (it may raise ImportError: torch missing)."""
    if finder not in _FINDERS:
        _FINDERS.append(finder)


def get(role: str) -> Any:
    """The function registered for ``role``, asking the finders when none is yet; None when none
    registers it. A finder's ImportError (a library the provider needs) propagates."""
    _check_role(role)
    if role not in _REGISTERED:
        for finder in list(_FINDERS):
            finder(role)
            if role in _REGISTERED:
                break
    return _REGISTERED.get(role)


__all__ = ["ROLES", "add_finder", "get", "register"]
