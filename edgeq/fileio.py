"""Atomic file output, crash leftovers and the run's scratch folder.

- :func:`atomic_path`: write to a temporary file beside the target, fsync it, rename it over the
  target, fsync the folder. An interrupted run (Ctrl-C, SIGTERM, crash, power cut, full disk)
  never leaves a half-written artifact; the previous file stays intact until the new one is
  complete. Temporary names are ``.<name>.<pid>-<random>.edgeq.tmp``.
- Ownership: a live temp file is held under an exclusive ``fcntl.flock`` by the process writing
  it, and a live scratch folder ``edgeq-run-<pid>-<random>`` under one on its lock file
  ``edgeq-run-<pid>-<random>.lock`` beside it, for the run's whole life. The kernel drops a lock
  when its process dies, whatever PID namespace it ran in, so the sweepers
  (:func:`sweep_stale`, :func:`sweep_stale_runs`) remove only what they can lock themselves:
  never a file or folder of a live process, by PID liveness alone (PIDs repeat, and differ
  between namespaces that share one ``/tmp``). A folder without a lock file (made by an older
  edgeq) is left alone.
- Leftovers: every temp file and scratch folder being used is registered; :func:`cleanup`
  (called by the CLI's SIGINT/SIGTERM handling) removes them. One killed with SIGKILL cannot
  clean up; the next :func:`atomic_path` in the same folder, and the next :func:`run_scratch`,
  remove what they can lock.
- :func:`run_scratch`: one folder per process, in ``$EDGEQ_SCRATCH`` when set (created if
  missing), else in the system temp folder (``$TMPDIR``); the CLI points :mod:`tempfile` at it,
  so every temporary folder of a run (edgeq's and the libraries') lives inside it and goes with
  it. What a long run must keep when it dies (policy-state rollouts, calibration ranges) is
  written beside its model or output instead, never here.

Torch-free, Python 3.8 compatible (on the robot's runtime path).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import secrets
import shutil
import stat
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Deque, Dict, Iterator, List, Optional, Set, TypeVar, Union

from .errors import EdgeqError, first_line

try:  # POSIX; elsewhere nothing can be proven dead, so the sweepers remove nothing
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

PathLike = Union[str, "os.PathLike[str]"]
T = TypeVar("T")

TMP_MARK = ".edgeq.tmp"
_TMP_RE = re.compile(r"^\..+\.(\d+)-[0-9a-f]{8}" + re.escape(TMP_MARK) + "$")
RUN_PREFIX = "edgeq-run-"
LOCK_SUFFIX = ".lock"
_RUN_RE = re.compile(r"^" + re.escape(RUN_PREFIX) + r"(\d+)-[0-9a-f]{8}$")
_RUN_LOCK_RE = re.compile(r"^" + re.escape(RUN_PREFIX) + r"(\d+)-[0-9a-f]{8}" + re.escape(LOCK_SUFFIX) + "$")
SCRATCH_ENV = "EDGEQ_SCRATCH"

_live_tmp: Dict[Path, Path] = {}  # temp file -> its target, while being written
_live_fd: Dict[Path, int] = {}  # temp file -> the descriptor holding its lock
_run_lock: Optional[int] = None  # descriptor holding the scratch folder's lock
_written: Deque[Path] = deque(maxlen=32)  # targets completed by this process (for the interrupt message)
_abandoned: Deque[Path] = deque(maxlen=32)  # targets whose write was cut short (old file left as it was)
_run_dir: Optional[Path] = None
_swept: Set[str] = set()  # folders already swept of stale temp files by this process


def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _lock(fd: int, wait: bool) -> bool:
    """Take an exclusive flock on ``fd``: True when taken (``wait``: block until it is)."""
    if fcntl is None:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except OSError:
        return False
    return True


def _same_inode(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(str(path), follow_symlinks=False)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


@contextlib.contextmanager
def _interrupts_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM (delivered when the block ends) where the platform can."""
    import signal

    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None:
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = mask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        mask(signal.SIG_SETMASK, old)


def _create_locked(path: Path, mode: int) -> Optional[int]:
    """Create ``path`` (O_EXCL) and hold an exclusive lock on it; None if a sweeper removed it
    before the lock was taken (the caller picks another name). OSError passes on."""
    fd = os.open(str(path), os.O_RDWR | os.O_CREAT | os.O_EXCL, mode)
    if fcntl is not None:
        _lock(fd, wait=True)  # a sweeper holding it now is removing it: wait, then see
        if not _same_inode(fd, path):
            os.close(fd)
            return None
    return fd


def _take_stale(path: Path) -> Optional[int]:
    """A descriptor locking ``path`` when no live process holds it (None when one does, or when
    it cannot be opened or locked: then it is not ours to remove)."""
    if fcntl is None:
        return None
    try:
        fd = os.open(str(path), os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    if _lock(fd, wait=False) and _same_inode(fd, path):
        return fd
    os.close(fd)
    return None


def temp_name(dest: Path) -> Path:
    """The temporary path used for ``dest`` by this process (random part fresh each call). Its
    name is valid UTF-8 even where ``dest``'s is not (each byte that is not shown as ``%ff``): the
    temp file is what a library (ONNX Runtime, OpenVINO) opens to check an output before its
    rename, and they take only UTF-8 paths."""
    name = dest.name
    if not is_utf8_name(name):
        name = "".join(c if is_utf8_name(c) else f"%{ord(c) & 0xFF:02x}" for c in name)
    return dest.with_name(f".{name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_MARK}")


def sweep_stale(folder: PathLike) -> List[Path]:
    """Remove edgeq temp files in ``folder`` that no live process holds locked; returns them."""
    removed: List[Path] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        p = Path(folder) / name
        if _TMP_RE.match(name) is None or p in _live_tmp:
            continue
        fd = _take_stale(p)
        if fd is None:
            continue
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
        finally:
            os.close(fd)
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
    if (
        e.filename is not None
        and TMP_MARK not in str(e.filename)
        and Path(str(e.filename)) not in (dest, dest.parent)
    ):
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
            fd = None
            for _ in range(8):  # a new name if a sweeper took the first one in the instant before its lock
                fd = _create_locked(tmp, _default_mode())
                if fd is not None:
                    break
                _live_tmp.pop(tmp, None)
                tmp = temp_name(dest)
                _live_tmp[tmp] = dest
            if fd is None:
                raise OSError(f"temporary file {tmp.name} was removed as it was made")
            _live_fd[tmp] = fd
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
        _close_lock(_live_fd.pop(tmp, None))


def _close_lock(fd: Optional[int]) -> None:
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)


def atomic_write_bytes(dest: PathLike, data: bytes) -> None:
    with atomic_path(dest) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(dest: PathLike, text: str) -> None:
    with atomic_path(dest) as tmp:
        tmp.write_text(text, encoding="utf-8")


# -- reading back: regular files only, within a size bound ----------------------------------------
_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def shown(value: Any, limit: int = 80) -> str:
    """``value`` (a path, a string) quoted for an error line: at most ``limit`` characters, its
    middle cut, bytes that are not UTF-8 shown as escapes (a name is never re-encoded into an error)."""
    text = os.fsdecode(value) if isinstance(value, (bytes, os.PathLike)) else str(value)
    try:  # bytes of a name that are not UTF-8 (surrogate escapes) shown as \xff, as the bytes they are
        text = os.fsencode(text).decode("utf-8", "backslashreplace")
    except (UnicodeError, ValueError):
        pass
    n = len(text)
    if n > 4 * limit:  # escape only what can be shown
        text = text[: 2 * limit] + text[-2 * limit :]
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    if len(text) > limit:
        text = f"{text[: limit // 2 - 2]}...{text[-(limit // 2 - 2) :]} ({n:,} characters)"
    return f"'{text}'"


def check_file_name(path: PathLike, what: str = "file") -> None:
    """A path an OS call can be given: no NUL byte. One line naming the name, so the user learns
    that the name was refused, not the file. (A name that is not valid UTF-8 is a name Linux
    allows: a library that takes only UTF-8 text is given the file's bytes instead,
    :func:`edgeq.runtime.onnx_meta.model_source`.)"""
    if "\x00" in os.fsdecode(path):
        raise EdgeqError(
            f"{what} {shown(path)}: a path with a NUL byte cannot name a file; give a plain path"
        )


def is_utf8_name(path: PathLike) -> bool:
    """Whether ``path``'s bytes are valid UTF-8 (what ONNX Runtime, OpenVINO and TensorRT take as a path)."""
    try:
        os.fsencode(path).decode("utf-8")
    except (UnicodeError, ValueError):
        return False
    return True


def check_regular(path: PathLike, what: str = "file") -> None:
    """One line when ``path`` is not a regular file, saying what it is: missing, a folder, a FIFO,
    a device or a socket (a FIFO is never opened, so never waited on)."""
    check_file_name(path, what)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise EdgeqError(f"{what} {shown(path)} does not exist") from None
    except OSError as e:
        raise EdgeqError(f"cannot read {what} {shown(path)}: {e.strerror or e}") from None
    if not stat.S_ISREG(mode):
        kind = next((text for test, text in _KINDS if test(mode)), "not a regular file")
        raise EdgeqError(f"{what} {shown(path)} is {kind}; expected a regular file")


def open_regular(path: PathLike, where: Optional[str] = None) -> int:
    """A read-only descriptor of ``path`` when it is a regular file: opened without blocking
    (``O_NONBLOCK``: a FIFO returns at once instead of waiting for a writer) and checked with
    ``fstat`` on the descriptor itself (no race with a rename). Anything else (a FIFO, a device,
    a socket, a folder, a name with a NUL byte) is one :class:`EdgeqError` line naming it."""
    where = where or shown(path)
    if "\x00" in os.fsdecode(path):
        raise EdgeqError(f"{where}: a path with a NUL byte cannot name a file; give a plain path")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        with contextlib.suppress(OSError):  # a socket cannot be opened at all: say what it is
            mode = os.stat(path).st_mode
            kind = next((text for test, text in _KINDS if test(mode)), None)
            if kind is not None:
                raise EdgeqError(f"{where} is {kind}; expected a regular file") from None
        raise EdgeqError(f"cannot read {where}: {e.strerror or e}") from None
    try:
        mode = os.fstat(fd).st_mode
    except OSError as e:  # pragma: no cover - fstat on an open descriptor
        os.close(fd)
        raise EdgeqError(f"cannot read {where}: {e.strerror or e}") from None
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = next((text for test, text in _KINDS if test(mode)), "not a regular file")
        raise EdgeqError(f"{where} is {kind}; expected a regular file")
    return fd


def _kind(path: PathLike, follow: bool = False) -> Optional[str]:
    """What ``path`` is when it is not a regular file (``a folder``, ``a FIFO`` ...), else None
    (also when it does not exist); ``follow``: of what a link points to."""
    try:
        mode = os.stat(path).st_mode if follow else os.lstat(path).st_mode
    except OSError:
        return None
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    return next((text for test, text in _KINDS if test(mode)), None)


@dataclass(frozen=True)
class LockState:
    """What :func:`exclusive_lock` got: whether the lock is held, how long it waited, and when it
    is not held, why (one line: another process holds it, or the lock file cannot be one)."""

    held: bool
    waited_s: float = 0.0
    why: str = ""


_given_up: Set[str] = set()  # lock files whose wait ran out in this process: not waited on again


@contextlib.contextmanager
def exclusive_lock(path: PathLike, wait_s: float) -> Iterator[LockState]:
    """Hold an exclusive ``fcntl.flock`` on the lock file ``path`` (made, with its folder, when
    missing) for the block, waiting at most ``wait_s`` seconds for another process to drop it;
    yields a :class:`LockState`. Never raises for the lock itself: a folder that cannot be made
    or written, a lock path that is a folder, FIFO, device or link, no ``fcntl`` here, or a wait
    that ran out yield ``held=False`` and the reason, so the caller goes on without it. A lock
    whose wait ran out once is tried without waiting for the rest of the process (a holder that
    outlasts one wait is not one measurement)."""
    path = Path(path)
    if fcntl is None:
        yield LockState(False, 0.0, "no file locks on this platform")
        return
    fd = -1
    try:
        for above in reversed(path.parents):  # EDGEQ_CACHE naming a file, /dev/null ...
            kind = _kind(above, follow=True) if os.path.exists(above) else "a folder"
            if kind != "a folder":
                raise OSError(0, f"{shown(above)} is {kind or 'a regular file'}, not a folder")
        path.parent.mkdir(parents=True, exist_ok=True)
        kind = _kind(path)
        if kind is not None:
            raise OSError(0, f"it is {kind}, not a lock file")
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
        fd = os.open(str(path), flags | getattr(os, "O_CLOEXEC", 0), 0o644)
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(0, f"it is {_kind(path) or 'not a regular file'}, not a lock file")
    except OSError as e:
        if fd >= 0:
            os.close(fd)
        yield LockState(False, 0.0, f"cannot lock {shown(path)}: {e.strerror or e}")
        return
    try:
        start = time.monotonic()
        deadline = start + (0.0 if str(path) in _given_up else max(0.0, float(wait_s)))
        held = _lock(fd, wait=False)
        while not held and time.monotonic() < deadline:
            time.sleep(0.05)
            held = _lock(fd, wait=False)
        waited = time.monotonic() - start
        if held:
            yield LockState(True, waited)
        else:
            _given_up.add(str(path))
            yield LockState(False, waited, f"another process holds the lock {shown(path)}")
    finally:
        os.close(fd)  # closing drops the lock


def read_regular(path: PathLike, where: Optional[str] = None, max_bytes: int = 1 << 20) -> bytes:
    """The bytes of the regular file ``path`` (:func:`open_regular`), refused in one line when it
    holds more than ``max_bytes``; never more than ``max_bytes + 1`` bytes are read (a file that
    grows while read is caught too). The one reader of every file edgeq reads back."""
    where = where or shown(path)
    fd = open_regular(path, where)
    try:
        size = os.fstat(fd).st_size
        if size > max_bytes:
            raise EdgeqError(f"{where} is {size:,} bytes; accepted: at most {max_bytes:,}")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise EdgeqError(f"cannot read {where}: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise EdgeqError(f"{where} is over {max_bytes:,} bytes; accepted: at most {max_bytes:,}")
    return data


def file_sha256(path: PathLike, max_bytes: Optional[int] = None) -> str:
    """Hex SHA-256 of a regular file (:func:`open_regular`: a FIFO is refused, never waited on),
    read in 1 MiB chunks; ``max_bytes``: refuse a larger file before hashing any of it."""
    fd = open_regular(path)
    h = hashlib.sha256()
    with os.fdopen(fd, "rb") as f:
        if max_bytes is not None and os.fstat(f.fileno()).st_size > max_bytes:
            raise EdgeqError(
                f"{shown(path)} is {os.fstat(f.fileno()).st_size:,} bytes; accepted: at most {max_bytes:,}"
            )
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# -- the run's scratch folder ------------------------------------------------------------------
def scratch_parent(parent: Optional[PathLike] = None) -> Path:
    """Where scratch folders live: ``parent``, else ``$EDGEQ_SCRATCH`` (created if missing), else
    the system temp folder (``$TMPDIR``)."""
    if parent is not None:
        return Path(parent)
    env = os.environ.get(SCRATCH_ENV, "")
    if env.strip():
        folder = Path(env).expanduser()
        if folder.exists() and not folder.is_dir():
            kind = next((text for test, text in _KINDS if test(folder.stat().st_mode)), "a regular file")
            raise WriteError(f"{SCRATCH_ENV}='{env}' is {kind}, not a folder; give a writable folder")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise WriteError(
                f"{SCRATCH_ENV}='{env}' cannot be used as the scratch folder: "
                f"{e.strerror or e}; give a writable folder"
            ) from None
        if not folder.is_dir():
            raise WriteError(f"{SCRATCH_ENV}='{env}' is not a folder; give a writable folder")
        return folder
    return Path(tempfile.gettempdir())


def _lock_path(folder: Path) -> Path:
    return folder.with_name(folder.name + LOCK_SUFFIX)


def sweep_stale_runs(parent: Optional[PathLike] = None) -> List[Path]:
    """Remove scratch folders (and their lock files) in ``parent`` (default: :func:`scratch_parent`)
    whose lock no live process holds; returns the folders (or lone lock files) removed. A folder
    without a lock file beside it is never removed."""
    parent = scratch_parent(parent)
    removed: List[Path] = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in sorted(names):
        if _RUN_LOCK_RE.match(name) is None:
            continue
        lock = parent / name
        folder = parent / name[: -len(LOCK_SUFFIX)]
        if _run_dir is not None and folder == _run_dir:
            continue
        fd = _take_stale(lock)
        if fd is None:
            continue
        try:
            if folder.is_dir() and not folder.is_symlink():
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
            else:
                removed.append(lock)
            with contextlib.suppress(OSError):
                lock.unlink()  # last: until now, the lock keeps every other sweeper out
        finally:
            os.close(fd)
    return removed


def run_scratch(parent: Optional[PathLike] = None) -> Path:
    """This process's one scratch folder (created on first use, after sweeping stale ones),
    held under its lock until :func:`remove_run_scratch`."""
    global _run_dir, _run_lock
    if _run_dir is None or not _run_dir.is_dir():
        remove_run_scratch()
        base = scratch_parent(parent)
        sweep_stale_runs(base)
        for _ in range(8):
            path = base.resolve() / f"{RUN_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
            # SIGINT/SIGTERM held from creating the lock file until it is recorded: an interrupt in
            # between would leave a lock file cleanup() does not know of
            with _interrupts_held():
                fd = _create_locked(_lock_path(path), 0o600)  # the lock first: the folder is never unowned
                if fd is None:
                    continue
                _run_dir, _run_lock = path, fd  # first: an interrupt right after mkdir still finds it
            path.mkdir(mode=0o700)
            break
        else:
            raise WriteError(f"cannot make a scratch folder in '{base}': its lock files kept disappearing")
    return _run_dir


def remove_run_scratch() -> None:
    global _run_dir, _run_lock
    if _run_dir is not None:
        shutil.rmtree(_run_dir, ignore_errors=True)
        with contextlib.suppress(OSError):
            _lock_path(_run_dir).unlink()
        _run_dir = None
    _close_lock(_run_lock)
    _run_lock = None


def written() -> List[Path]:
    """Targets this process has completed (renamed into place) that are still there: a file it
    wrote in the run's scratch folder, or removed once used, is not kept, so never named as kept."""
    return [p for p in _written if p.is_file()]


def cleanup() -> List[Path]:
    """Remove the temp files still registered and the run's scratch folder; returns the targets
    whose write was abandoned in this process (their previous file, if any, is untouched)."""
    for tmp, dest in list(_live_tmp.items()):
        with contextlib.suppress(OSError):
            tmp.unlink()
        _live_tmp.pop(tmp, None)
        _close_lock(_live_fd.pop(tmp, None))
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
