"""Atomic file output, crash leftovers and the run's scratch folder.

- :func:`atomic_path`: write to a temporary file beside the target, fsync it, rename it over the
  target, fsync the folder. An interrupted run (Ctrl-C, SIGTERM, crash, power cut, full disk)
  never leaves a half-written artifact; the previous file stays intact until the new one is
  complete. Temporary names are ``.<name>.<pid>-<random>.edgeq.tmp``.
- Leftovers: every temp file and scratch folder being used is registered; :func:`cleanup`
  (called by the CLI's SIGINT/SIGTERM handling) removes them. One killed with SIGKILL cannot
  clean up; the next :func:`atomic_path` in the same folder, and the next :func:`run_scratch`,
  remove those of a process that no longer runs (the pid is in the name).
- :func:`run_scratch`: one folder per process in the system temp folder
  (``edgeq-run-<pid>-<random>``); the CLI points :mod:`tempfile` at it, so every temporary folder of
  a run (edgeq's and the libraries') lives inside it and goes with it.

Torch-free, Python 3.8 compatible (on the robot's runtime path).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import secrets
import shutil
import tempfile
from collections import deque
from pathlib import Path
from typing import Any, Callable, Deque, Dict, Iterator, List, Optional, Set, TypeVar, Union

from .errors import EdgeqError, first_line

PathLike = Union[str, "os.PathLike[str]"]
T = TypeVar("T")

TMP_MARK = ".edgeq.tmp"
_TMP_RE = re.compile(r"^\..+\.(\d+)-[0-9a-f]{8}" + re.escape(TMP_MARK) + "$")
RUN_PREFIX = "edgeq-run-"
_RUN_RE = re.compile(r"^" + re.escape(RUN_PREFIX) + r"(\d+)-[0-9a-f]{8}$")

_live_tmp: Dict[Path, Path] = {}  # temp file -> its target, while being written
_written: Deque[Path] = deque(maxlen=32)  # targets completed by this process (for the interrupt message)
_abandoned: Deque[Path] = deque(maxlen=32)  # targets whose write was cut short (old file left as it was)
_run_dir: Optional[Path] = None
_swept: Set[str] = set()  # folders already swept of stale temp files by this process


def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    except OSError:
        return True
    return True


def temp_name(dest: Path) -> Path:
    """The temporary path used for ``dest`` by this process (random part fresh each call)."""
    return dest.with_name(f".{dest.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_MARK}")


def sweep_stale(folder: PathLike) -> List[Path]:
    """Remove edgeq temp files in ``folder`` whose writing process no longer runs; returns them."""
    removed: List[Path] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TMP_RE.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        p = Path(folder) / name
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def fsync_dir(folder: PathLike) -> None:
    """Make a rename / create in ``folder`` durable (no-op where folders cannot be opened)."""
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class WriteError(EdgeqError, OSError):
    """An OS error while writing an artifact, as one line naming it (still an ``OSError``)."""


def _os_error(dest: Path, e: OSError) -> BaseException:
    """One line naming ``dest``; an OSError about another file (an input read while writing)
    is passed on unchanged."""
    if e.filename is not None and TMP_MARK not in str(e.filename) and Path(str(e.filename)) not in (dest, dest.parent):
        if not str(dest).startswith(str(e.filename)):  # not a folder above dest either
            return e
    return WriteError(f"cannot write '{dest}': {e.strerror or str(e) or type(e).__name__}")


@contextlib.contextmanager
def atomic_path(dest: PathLike) -> Iterator[Path]:
    """Yield a temporary path in ``dest``'s folder; on success it replaces ``dest`` atomically.

    The temp file is fsynced before the rename and the folder after it. OS errors (read-only
    folder, full disk, a file where a folder should be) become one :class:`EdgeqError` naming
    ``dest``; the temp file is removed on any failure or interrupt.
    """
    dest = Path(dest)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _os_error(dest, e) from None
    folder_key = str(dest.parent.resolve())
    if folder_key not in _swept:  # once per folder and process: a trainer writes thousands of files
        _swept.add(folder_key)
        sweep_stale(dest.parent)
    tmp = temp_name(dest)
    _live_tmp[tmp] = dest
    try:
        try:
            fd = os.open(str(tmp), os.O_WRONLY | os.O_CREAT | os.O_EXCL, _default_mode())
            os.close(fd)
            os.chmod(tmp, _default_mode())
        except OSError as e:
            raise _os_error(dest, e) from None
        try:
            yield tmp
            if not tmp.is_file():
                raise EdgeqError(f"cannot write '{dest}': the writer left no file")
            _fsync_file(tmp)
            os.replace(tmp, dest)
            fsync_dir(dest.parent)
        except OSError as e:
            raise _os_error(dest, e) from None
        _written.append(dest)
    except BaseException:
        _abandoned.append(dest)
        raise
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
        _live_tmp.pop(tmp, None)


def atomic_write_bytes(dest: PathLike, data: bytes) -> None:
    with atomic_path(dest) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(dest: PathLike, text: str) -> None:
    with atomic_path(dest) as tmp:
        tmp.write_text(text, encoding="utf-8")


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# -- the run's scratch folder ------------------------------------------------------------------
def sweep_stale_runs(parent: Optional[PathLike] = None) -> List[Path]:
    """Remove ``edgeq-run-*`` folders in the system temp folder whose process no longer runs."""
    parent = Path(parent) if parent is not None else Path(tempfile.gettempdir())
    removed: List[Path] = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in names:
        m = _RUN_RE.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        shutil.rmtree(parent / name, ignore_errors=True)
        removed.append(parent / name)
    return removed


def run_scratch(parent: Optional[PathLike] = None) -> Path:
    """This process's one scratch folder (created on first use, after sweeping stale ones)."""
    global _run_dir
    if _run_dir is None or not _run_dir.is_dir():
        parent = Path(parent) if parent is not None else Path(tempfile.gettempdir())
        sweep_stale_runs(parent)
        path = parent.resolve() / f"{RUN_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        _run_dir = path  # first: an interrupt right after mkdir still finds it to remove
        path.mkdir(mode=0o700)
    return _run_dir


def remove_run_scratch() -> None:
    global _run_dir
    if _run_dir is not None:
        shutil.rmtree(_run_dir, ignore_errors=True)
        _run_dir = None


def in_progress() -> List[Path]:
    """Targets being written right now (their temp files exist)."""
    return list(_live_tmp.values())


def written() -> List[Path]:
    """Targets this process has completed (renamed into place)."""
    return list(_written)


def cleanup() -> List[Path]:
    """Remove the temp files still registered and the run's scratch folder; returns the targets
    whose write was abandoned in this process (their previous file, if any, is untouched)."""
    for tmp, dest in list(_live_tmp.items()):
        with contextlib.suppress(OSError):
            tmp.unlink()
        _live_tmp.pop(tmp, None)
        _abandoned.append(dest)
    remove_run_scratch()
    return list(dict.fromkeys(_abandoned))


@contextlib.contextmanager
def working_folder(folder: PathLike) -> Iterator[Path]:
    """Run a block with ``folder`` as the current folder (for libraries that write scratch files
    into the cwd, e.g. ONNX Runtime's symbolic shape inference); restores it after. Process-wide:
    use around single-threaded library calls, with absolute paths."""
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield Path(folder)
    finally:
        os.chdir(old)


def library_call(what: str, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Call a library function; whatever it raises (its own exception types, multi-line C++
    messages) becomes one :class:`EdgeqError` line naming ``what``. EdgeqError, interrupts and
    MemoryError pass through."""
    try:
        return fn(*args, **kwargs)
    except (EdgeqError, MemoryError):
        raise
    except Exception as e:
        raise EdgeqError(f"{what} failed: {first_line(e)}") from None


def save_figure(fig: Any, path: Union[str, Path], dpi: Optional[int] = None) -> Path:
    """Lay out a matplotlib figure, write it as a PNG atomically (temp file beside the target,
    fsynced, renamed) and close it. Every plot edgeq writes goes through here."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", **({"dpi": dpi} if dpi else {}))
    plt.close(fig)
    return path
