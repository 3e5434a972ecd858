"""The output guard every command calls before it starts work, and the CLI's interrupt handling.

:func:`guard` refuses, with one line and exit 2, before any work: what
:func:`edgeq.outputs.check_outputs` refuses (an output that is one of the command's inputs, by
resolved path or device + inode; two outputs that are one file; a wrong suffix or kind; an
unwritable folder; implemented there once, for commands, recipes and studies alike), an input
that is a FIFO, a device or a socket (:func:`check_inputs`), and a seed outside ``0 .. 2**32 - 1``
or a count outside its bounds.

:func:`begin` / :func:`interrupted` / :func:`end` are what ``edgeq.cli.app.main`` calls: SIGTERM
and SIGINT both unwind the command (so every ``atomic_path`` removes its temp file), the run's
scratch folder (:func:`edgeq.fileio.run_scratch`, where :mod:`tempfile` points during a run) is
removed, and one line says what was kept. Exit 130 for Ctrl-C, 143 for SIGTERM. During a run,
stdout prints any file name (the bytes of one that are not UTF-8 as ``\\xff``, never a
``UnicodeEncodeError`` after the work is done).
"""

from __future__ import annotations

import contextlib
import os
import signal
import stat
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any, Dict, Mapping, NoReturn, Optional, Sequence, Tuple, Union

from .. import fileio
from ..errors import NAME_ERRORS, EdgeqError, one_line
from ..fileio import PathLike

DIR = "folder"  # the kind of an output that is a folder
MAX_SEED = 2**32 - 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so the command unwinds like on Ctrl-C."""


# the one output guard, shared with recipes (edgeq.outputs)
from ..outputs import check_output, check_outputs, same_file, writable_folder  # noqa: E402,F401


def data_path(data: Optional[str]) -> Optional[Path]:
    """A ``--data`` value as an input path for :func:`guard`: None for a source that names no file
    (``sim``, ``synth``), so only files that are really read are protected."""
    return Path(data) if data and Path(data).exists() else None


def guard(
    inputs: Sequence[Union[None, PathLike, Tuple[str, PathLike]]] = (),
    outputs: Optional[Mapping[str, Tuple[Optional[PathLike], Union[str, Sequence[str]]]]] = None,
    seed: Optional[int] = None,
    counts: Optional[Mapping[str, Tuple[Optional[int], int, int]]] = None,
    records: Sequence[Union[PathLike, Tuple[str, PathLike]]] = (),
) -> None:
    """Check a command's paths and numbers before it starts; see the module docstring. The paths
    are checked by :func:`edgeq.outputs.check_outputs`, the one output guard.

    ``inputs``: every file the command reads (or ``(what, path)`` pairs, named in the message);
    ``outputs``: option name -> (path or None, artifact suffix(es) or :data:`DIR`);
    ``counts``: option name -> (value or None, lowest, highest accepted);
    ``records``: files the command reads whose reader skips a bad one with a note (a study's
    trial records): never written over, but not refused here for what they are.
    """
    if seed is not None and not (0 <= int(seed) <= MAX_SEED):
        raise EdgeqError(f"--seed {seed} is not accepted; expected a whole number 0 .. {MAX_SEED}")
    for option, (value, lo, hi) in (counts or {}).items():
        if value is not None and not (lo <= int(value) <= hi):
            raise EdgeqError(
                f"{option} {value} is not accepted: it must be a whole number >= {lo} and <= {hi:,}"
            )
    check_inputs(inputs)
    check_outputs(list(inputs) + list(records), outputs)


def check_inputs(inputs: Sequence[Union[None, PathLike, Tuple[str, PathLike]]]) -> None:
    """An input that is there is a regular file or a folder (a data folder): a FIFO, a device or
    a socket is named as what it is, before any work and without being opened (a FIFO is never
    waited on). A missing input is left to its reader (a zoo name is no file)."""
    for item in inputs:
        if item is None:
            continue
        what, path = item if isinstance(item, tuple) else ("", item)
        if str(path) == "":
            continue
        try:
            mode = os.stat(path).st_mode
        except (OSError, ValueError):  # missing, unreadable, a NUL byte: its reader says which
            continue
        if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            fileio.check_regular(path, what or "input file")


# -- interrupts, the scratch folder --------------------------------------------------------------
_state: Dict[str, Any] = {"handlers": None, "tempdir": None, "signalled": 0, "closing": False}


def _handler(signum: int, frame: Any) -> None:
    if _state["signalled"] or _state["closing"]:  # already unwinding / cleaning up: let it finish
        _state["signalled"] = _state["signalled"] or signum
        return
    _state["signalled"] = signum
    if signum == signal.SIGTERM:
        raise Terminated()
    raise KeyboardInterrupt()


def begin() -> None:
    """Install the SIGINT/SIGTERM handlers and point :mod:`tempfile` at the run's scratch folder."""
    _state["signalled"], _state["closing"] = 0, False
    if threading.current_thread() is threading.main_thread() and _state["handlers"] is None:
        _state["handlers"] = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in _state["handlers"]:
            signal.signal(s, _handler)
    _state["tempdir"] = tempfile.tempdir
    _state["streams"] = [r for r in (_print_names(sys.stdout), _print_names(sys.stderr)) if r is not None]
    try:
        tempfile.tempdir = str(fileio.run_scratch())
    except OSError as e:  # no writable temp folder: libraries will say so when they need one
        fileio.remove_run_scratch()
        if os.environ.get(fileio.SCRATCH_ENV, "").strip():  # a folder asked for by name: never ignored
            print(f"error: {e}", file=sys.stderr)
            end()
            sys.exit(2)
    except KeyboardInterrupt as e:  # a signal already, before the command started
        end_now(e)


def _print_names(stream: Any) -> Optional[Tuple[Any, str]]:
    """Let ``stream`` print any file name as an error line shows it: a strict stdout (a UTF-8
    locale's) and stderr (``backslashreplace``: ``\\udcff``) take the bytes of a name that are
    not UTF-8 as ``\\xff`` (:data:`edgeq.errors.NAME_ERRORS`), never raising after the work is
    done. Returns (stream, its errors) to restore, or None if unchanged."""
    errors = getattr(stream, "errors", None)
    if errors not in ("strict", "backslashreplace") or not hasattr(stream, "reconfigure"):
        return None  # surrogateescape (a C locale's stdout) writes the name's bytes as they are
    try:
        stream.reconfigure(errors=NAME_ERRORS)
    except Exception:  # noqa: BLE001 - a stream that cannot change keeps its rule
        return None
    return stream, errors


def end_now(exc: BaseException) -> NoReturn:
    """Interrupted before ``main``'s try block: clean up and exit like :func:`end`."""
    try:
        interrupted(exc)
    finally:
        end()


def end() -> None:
    """Remove the scratch folder, restore the handlers and :mod:`tempfile`; after a signal, say
    what was kept and exit 130 / 143 (typer turns the interrupt into a silent exit 130)."""
    _state["closing"] = True  # a signal from here on is only recorded
    try:
        fileio.remove_run_scratch()
        if _state["signalled"]:
            interrupted(Terminated() if _state["signalled"] == signal.SIGTERM else KeyboardInterrupt())
    finally:
        tempfile.tempdir = _state["tempdir"]
        for stream, errors in _state.pop("streams", None) or ():
            with contextlib.suppress(Exception):
                stream.reconfigure(errors=errors)
        handlers, _state["handlers"] = _state["handlers"], None
        if handlers is not None:
            for s, h in handlers.items():
                with contextlib.suppress(ValueError, TypeError):
                    signal.signal(s, h)
        _state["closing"] = False


def interrupted(exc: BaseException) -> NoReturn:
    """After Ctrl-C / SIGTERM: remove leftovers, print one line saying what was kept, exit."""
    term = isinstance(exc, Terminated) or _state["signalled"] == signal.SIGTERM
    _state["signalled"] = 0
    abandoned = fileio.cleanup()
    tempfile.tempdir = _state["tempdir"]
    done = list(dict.fromkeys(fileio.written()))
    parts = (
        [
            "kept "
            f"{', '.join(str(p) for p in done[:3])}{f' and {len(done) - 3} more' if len(done) > 3 else ''} "
            "(complete)"
        ]
        if done
        else []
    )
    for p in abandoned:
        parts.append(
            f"{p} not written ({'its previous file is unchanged' if p.exists() else 'no file made'})"
        )
    what = "; ".join(parts) if parts else "no output was written"
    print(
        one_line(f"interrupted ({'SIGTERM' if term else 'Ctrl-C'}): {what}; temporary files removed"),
        file=sys.stderr,
    )
    sys.exit(143 if term else 130)


def os_failure(exc: BaseException) -> NoReturn:
    """An OS error or a failed allocation that no library call turned into an EdgeqError: one line."""
    if isinstance(exc, MemoryError):
        print(
            f"error: out of memory ({exc or 'allocation failed'}); use smaller sizes or counts",
            file=sys.stderr,
        )
    else:
        e = exc if isinstance(exc, OSError) else OSError(str(exc))
        where = f"{fileio.shown(e.filename, 200)}: " if e.filename else ""
        print(f"error: {where}{e.strerror or e}", file=sys.stderr)
    sys.exit(2)
