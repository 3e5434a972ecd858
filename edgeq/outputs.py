"""The output guard: what every command, recipe and library caller checks before writing.

:func:`check_outputs` refuses, with one line, before any work:

- an output that resolves to one of the inputs (same path, a symlink to it, a hard link:
  compared by resolved path and by ``os.stat`` device + inode), or to another output;
- the same for the files a command writes beside its named outputs (an INT8 file's twin copy
  and cells graph, an engine's sidecar, a curve beside a model, the ranges a dying calibration
  keeps): each command declares them all, :func:`sidecar` names the fixed ones and
  :class:`Matching` the ones whose name holds a key known only at run time;
- an output without its artifact's suffix (``--json`` must end in ``.json`` ...), a file output
  that is an existing folder or not a regular file, a folder output that is a file;
- an output whose folder cannot be written (a path under a file, a read-only or immutable
  folder, ``/proc``): checked by creating and removing a probe file there, the only test that
  agrees with the kernel (root passes mode checks).

``edgeq.cli.guard.guard`` (every command) and :func:`edgeq.recipe.load_recipe` (a whole recipe,
before its first stage) both call it. Torch-free.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from . import fileio
from .errors import EdgeqError
from .fileio import PathLike

DIR = "folder"  # the kind of an output that is a folder
Kind = Union[str, Sequence[str]]


def _stat(path: Path) -> Optional[os.stat_result]:
    try:
        return os.stat(path)
    except OSError:
        return None


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file: equal resolved paths, or equal device and inode."""
    if a.resolve() == b.resolve():
        return True
    sa, sb = _stat(a), _stat(b)
    return sa is not None and sb is not None and (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


@dataclass(frozen=True)
class Matching:
    """The files a command may write in ``folder`` under names fixed only at run time: every name
    the regular expression ``pattern`` matches (``shown``: how a message writes them)."""

    folder: Path
    pattern: str
    shown: str

    def holds(self, path: Path) -> bool:
        return re.match(self.pattern, path.name) is not None and same_file(path.parent, self.folder)

    def __str__(self) -> str:
        return str(self.folder / self.shown)


def sidecar(option: str, path: Optional[PathLike], what: str, name: Any, kind: Kind) -> Dict[str, Any]:
    """``{"<what> of <option>": (the sibling's path, kind)}``: a file written beside the output
    ``path`` under ``name(path)`` (nothing when ``path`` is None), to declare with it."""
    if path is None:
        return {}
    return {f"{what} of {option}": (name(Path(path)), kind)}


def engine_files(what: str, engine: Optional[PathLike], calibration: bool = False) -> Dict[str, Any]:
    """A TensorRT engine a command builds and the files written beside it, to declare with it: its
    sidecar (:func:`edgeq.runtime.trt.engine_info.sidecar_path`) and, ``calibration`` (implicit
    INT8), its calibration cache and the cache's facts (:func:`edgeq.runtime.trt.build.default_cache_path`,
    :func:`edgeq.runtime.trt.calibrator.cache_sidecar_path`)."""
    if engine is None:
        return {}
    from .runtime.trt.build import default_cache_path
    from .runtime.trt.calibrator import cache_sidecar_path
    from .runtime.trt.engine_info import sidecar_path

    engine = Path(engine)
    files: Dict[str, Any] = {
        what: (engine, ".engine"),
        f"the sidecar of {what}": (sidecar_path(engine), ".json"),
    }
    if calibration:
        cache = default_cache_path(engine)
        files[f"the calibration cache of {what}"] = (cache, ".calib")
        files[f"the calibration facts of {what}"] = (cache_sidecar_path(cache), ".json")
    return files


def writable_folder(option: str, path: Path) -> None:
    """The nearest existing folder above ``path`` is a folder we can create files in."""
    folder = path.parent
    while not folder.exists():
        if folder.is_symlink():  # dangling link
            raise EdgeqError(f"{option} '{path}': '{folder}' is a broken link")
        folder = folder.parent
    if not folder.is_dir():
        raise EdgeqError(f"{option} '{path}' is under '{folder}', which is a file, not a folder")
    try:
        probe = fileio.temp_name(folder / ".probe")
        fd = os.open(str(probe), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise EdgeqError(f"{option} '{path}': cannot write in folder '{folder}': {e.strerror or e}") from None


def check_output(option: str, path: Path, kind: Kind) -> None:
    if kind == DIR:
        if path.exists() and not path.is_dir():
            raise EdgeqError(f"{option} '{path}' is a file; expected a folder (it is created if missing)")
        writable_folder(option, path / "x")
        return
    suffixes = (kind,) if isinstance(kind, str) else tuple(kind)
    if not any(path.name.lower().endswith(s) for s in suffixes):
        raise EdgeqError(f"{option} '{path}' must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise EdgeqError(f"{option} '{path}' is a folder; give a file path ending in {' or '.join(suffixes)}")
    if path.exists() and not path.is_file():
        raise EdgeqError(f"{option} '{path}' exists and is not a regular file; choose another path")
    writable_folder(option, path)


def check_outputs(
    inputs: Sequence[Union[None, PathLike, Tuple[str, PathLike]]] = (),
    outputs: Optional[Mapping[str, Tuple[Optional[PathLike], Kind]]] = None,
    prefix: str = "",
) -> None:
    """Refuse outputs that are inputs, twice named, of the wrong kind or unwritable (module doc).

    ``inputs``: paths (or ``(name, path)`` pairs, named in the message) the run reads;
    ``outputs``: option name -> (path, :class:`Matching` or None, artifact suffix(es) or
    :data:`DIR`): every file the run writes, the siblings of its named outputs included;
    ``prefix``: put before every message (a recipe's file name).
    """
    ins: List[Tuple[str, Path]] = []
    for item in inputs:
        if item is None:
            continue
        name, p = item if isinstance(item, tuple) else ("", item)
        if str(p) != "":
            ins.append((name, Path(p)))
    seen: List[Tuple[str, Path]] = []
    patterns: List[Tuple[str, Matching]] = [
        (option, value) for option, (value, _kind) in (outputs or {}).items() if isinstance(value, Matching)
    ]
    for option, m in patterns:
        for what, other in ins:
            if m.holds(other):
                raise EdgeqError(
                    f"{prefix}{option} ({m}) would write over or remove the input '{other}'"
                    f"{', ' + what if what else ''}; rename that file or choose another output"
                )
    for option, (value, _kind) in (outputs or {}).items():
        if value is None or isinstance(value, Matching):
            continue
        path = Path(value)
        for other_opt, m in patterns:
            if m.holds(path):
                raise EdgeqError(
                    f"{prefix}{option} '{path}' is a name {other_opt} ({m}) takes; give another path"
                )
        for what, other in ins:
            if same_file(path, other) and what:
                raise EdgeqError(f"{prefix}{option} would write over '{other}', {what}; choose another file")
            if same_file(path, other):
                raise EdgeqError(
                    f"{prefix}{option} '{path}' is the input '{other}'; edgeq never writes over "
                    "a file it reads"
                )
        for other_opt, other in seen:
            if same_file(path, other) and str(path) == str(other):
                raise EdgeqError(
                    f"{prefix}{other_opt} and {option} are the same file '{path}'; give two paths"
                )
            if same_file(path, other):
                raise EdgeqError(
                    f"{prefix}{option} '{path}' and {other_opt} '{other}' are the same file; give two paths"
                )
        seen.append((option, path))
    for option, (value, kind) in (outputs or {}).items():  # then each one's kind and folder
        if value is None:
            continue
        try:
            if isinstance(value, Matching):
                writable_folder(option, value.folder / value.shown)
                continue
            check_output(option, Path(value), kind)
        except EdgeqError as e:
            raise EdgeqError(f"{prefix}{e}") from None
