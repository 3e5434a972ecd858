"""Checks a command makes before its first unit of work: everything it will need is here.

A command that would calibrate for minutes and then find TensorRT missing, or time a benchmark
and then fail to import matplotlib for ``--plot``, wastes the user's time. Each command calls
these first (after :func:`edgeq.cli.guard.guard`, which checks its paths and counts):

- :func:`backends`: every backend named on the command line can start here
  (``BackendInfo.why_not``: the library, TensorRT's version, a CUDA device);
- :func:`library`: an optional library an option needs (matplotlib for ``--plot``, pybullet for
  the simulator), named with the pip extra that installs it;
- :func:`data_source`: ``--data``; its default on an install without the simulator is
  ``synth`` (with a note) instead of ``sim``; an explicit ``sim`` there is an error unless the
  policy states are already cached;
- :func:`space`: free disk space for large scratch data (policy-state caches, heightmap sets).

Each failure is one :class:`edgeq.errors.EdgeqError` line. Torch-free, Python 3.8 syntax.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path
from typing import Iterable, Optional, Sequence

from ..errors import EdgeqError, MissingDependency

#: Bytes of one 224 x 224 heightmap as the caches hold it (uint8 RGB + float32 depth).
HEIGHTMAP_BYTES = 224 * 224 * (3 + 4)
#: Kept free beyond an estimate.
MARGIN_BYTES = 64 * 2**20
#: Libraries and the extra that installs each (as edgeq.cli.app.MODULE_EXTRAS).
EXTRAS = {
    "matplotlib": "tools",
    "pybullet": "sim",
    "torch": "tools",
    "onnx": "tools",
    "tensorrt": "tensorrt",
    "openvino": "openvino",
    "polygraphy": "tensorrt",
}


def installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def library(module: str, purpose: str) -> None:
    """``module`` can be imported, else one line naming ``purpose`` (an option) and the extra."""
    if not installed(module):
        raise MissingDependency(module, EXTRAS.get(module, "tools"), purpose)


def plot(path: Optional[object], option: str = "--plot") -> None:
    """matplotlib for a picture that was asked for."""
    if path is not None:
        library("matplotlib", option)


def backends(names: Iterable[str], model: Optional[object] = None) -> None:
    """Every named backend (not ``auto``, which falls back by itself) can start here."""
    from ..runtime.backends import backend_info

    for name in names:
        key = name.strip().lower()
        if not key or key == "auto" or key in ("torch-bf16",):
            continue
        info = backend_info(key)
        why = info.why_not()
        if why is not None:
            raise EdgeqError(
                f"backend '{info.name}' cannot start here: {why}; `edgeq backends --explain` lists "
                "the ones that can"
            )


def _has_policy_cache(models: Sequence[Optional[object]]) -> bool:
    for m in models:
        if m is None:
            continue
        p = Path(str(m))
        folder = p.parent / "policy-states"
        if folder.is_dir() and any(folder.glob(f"{p.stem}-*.npz")):
            return True
    return False


def data_source(
    data: Optional[str],
    models: Sequence[Optional[object]] = (),
    option: str = "--data",
    note: Optional[callable] = None,
) -> str:
    """The ``--data`` to use: ``data``, or its default (``sim`` where the simulator is installed, else
    ``synth`` with a note); an explicit ``sim`` without pybullet must find its states cached."""
    if data is None:
        if installed("pybullet") or _has_policy_cache(models):
            return "sim"
        if note is not None:
            note(
                f"note: {option} defaults to synth here (synthetic tabletops): pybullet is not installed, "
                f"so no policy states can be rolled out; pip install 'edgeq[sim]' for {option} sim, or give "
                "a VPG log folder"
            )
        return "synth"
    if data == "sim" and not installed("pybullet") and not _has_policy_cache(models):
        raise EdgeqError(
            f"{option} sim rolls out policy states in the simulator, but pybullet is not installed; "
            f"install it with: pip install 'edgeq[sim]', or give {option} synth or a VPG log / .npz folder"
        )
    return data


def space(folder: object, need: int, what: str) -> None:
    """At least ``need`` bytes (+ a margin) free where ``folder`` (or its nearest existing parent) lies."""
    p = Path(str(folder)).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        free = shutil.disk_usage(str(p)).free
    except OSError:
        return  # the output guard reports an unusable folder
    if free < need + MARGIN_BYTES:
        raise EdgeqError(
            f"{what} needs about {_mb(need + MARGIN_BYTES)} free in '{p}', which has {_mb(free)}; "
            "free some space or choose another folder"
        )


def heightmaps_space(folder: object, count: int, what: str) -> None:
    space(folder, int(count) * HEIGHTMAP_BYTES, what)


def _mb(n: int) -> str:
    return f"{n / 2**30:.1f} GB" if n >= 2**30 else f"{n / 2**20:.0f} MB"


def scratch_folder() -> str:
    import tempfile

    return tempfile.gettempdir() or os.getcwd()
