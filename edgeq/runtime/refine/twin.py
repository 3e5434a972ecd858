"""The INT8 file's ``refine`` entry, its float twin and the twin's cells graph, checked.

An INT8 file made by ``edgeq calibrate`` names, in ``edgeq.info``:

- ``float_model`` / ``float_sha256``: the fp32 model it was calibrated from (the *twin*), a plain
  file name in the INT8 file's own folder;
- ``cells``: the twin's cells graph (``model``, ``sha256``) and the pixel rule fitted on held-out
  policy states (``bound``, ``cap``, ``coverage``, ``states``, ``scenes``), when the network's
  receptive field could be derived;
- ``bound`` / ``max_rotations``: the whole-rotation rule (older files have only this), and
  ``default`` / ``default_k``: the mode the file asks for.

Every field read back is checked for type and range here, once: a bad value is a one-line error
naming the key. Torch-free, Python 3.8.
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional

from ...errors import EdgeqError
from .mode import Mode

MAX_BOUND = 1e6  # Q units; a Q map's span is ~1
MAX_TWIN_BYTES = 1 << 31  # 2 GiB: no Q-network twin is larger; checked before hashing
DEFAULTS = ("cells", "adaptive", "fixed")


def _shown(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _bound(
    entry: Dict[str, Any], key: str, where: str, required: bool = False, prefix: str = ""
) -> Optional[float]:
    v = entry.get(key)
    key = prefix + key
    if v is None and not required:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, int) and abs(v) > MAX_BOUND):
        raise EdgeqError(
            f"'{where}': edgeq.info refine.{key} {_shown(v)} is not a finite Q difference 0 .. {MAX_BOUND:g}"
        )
    v = float(v)
    if not (math.isfinite(v) and 0 <= v <= MAX_BOUND):
        raise EdgeqError(
            f"'{where}': edgeq.info refine.{key} {_shown(v)} is not a finite Q difference 0 .. {MAX_BOUND:g}"
        )
    return v


def _count(
    entry: Dict[str, Any],
    key: str,
    lo: int,
    hi: int,
    where: str,
    default: Optional[int] = None,
    prefix: str = "",
) -> int:
    v = entry.get(key, default)
    key = prefix + key
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise EdgeqError(f"'{where}': edgeq.info refine.{key} {_shown(v)} is not a whole number {lo} .. {hi}")
    return v


def _file_name(v: Any, key: str, where: str) -> str:
    ok = (
        isinstance(v, str)
        and 0 < len(v) <= 255
        and v not in (".", "..")
        and not v.startswith(".")
        and not any(c in v for c in "/\\\x00")
        and v == v.strip()
    )
    if not ok:
        raise EdgeqError(
            f"'{where}': edgeq.info refine.{key} {_shown(v)} is not a plain file name in the INT8 "
            "file's folder"
        )
    return v


def _sha(v: Any, key: str, where: str) -> str:
    if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
        raise EdgeqError(f"'{where}': edgeq.info refine.{key} {_shown(v)} is not a sha256 hex digest")
    return v


@dataclass(frozen=True)
class CellsEntry:
    model: str
    sha256: str
    bound: float
    cap: int
    coverage: Optional[float]
    states: Optional[int]
    scenes: Optional[int]
    windows_mean: Optional[float] = None  # cell blocks per step on the held-out states
    float_work_mean: Optional[float] = None  # rotation-equivalents per step on the held-out states


@dataclass(frozen=True)
class RefineEntry:
    """The checked ``refine`` entry of an INT8 file."""

    float_model: str
    float_sha256: str
    default: str  # cells | adaptive | fixed
    default_k: int
    bound: Optional[float]  # whole-rotation rule
    max_rotations: int
    cells: Optional[CellsEntry]

    def mode(self, word: str, k: int, num_rotations: int, where: str) -> Mode:
        """The mode a request word (``auto``, ``cells``, ``adaptive``, ``fixed``) gives on this file."""
        if word == "auto":
            word = self.default
            if word == "cells" and self.cells is None:
                word = "adaptive" if self.bound is not None else "fixed"
            if word == "adaptive" and self.bound is None:
                word = "fixed"
            k = self.default_k
        if word == "cells":
            if self.cells is None:
                raise EdgeqError(
                    f"'{where}' has no cells rule (its network's receptive field could not be derived, "
                    "or it was calibrated by an older edgeq); use refine=adaptive or a number of rotations"
                )
            return Mode("cells", bound=self.cells.bound, cap=min(self.cells.cap, num_rotations))
        if word == "adaptive":
            if self.bound is None:
                raise EdgeqError(
                    f"'{where}' has no measured rotation bound (calibrated without held-out states); "
                    "give refine=k"
                )
            return Mode("rotations", k=min(self.max_rotations, num_rotations), bound=self.bound)
        return Mode("rotations", k=min(int(k), num_rotations))


def refine_entry(file_info: Any, where: str, num_rotations: int) -> Optional[RefineEntry]:
    """The INT8 file's ``refine`` entry, checked field by field (None: the file names no twin)."""
    entry = file_info.get("refine") if isinstance(file_info, dict) else None
    if entry is None:
        return None
    if not isinstance(entry, dict):
        raise EdgeqError(f"'{where}': edgeq.info refine is {type(entry).__name__}; expected an object")
    name = _file_name(entry.get("float_model"), "float_model", where)
    sha = _sha(entry.get("float_sha256"), "float_sha256", where)
    default = entry.get("default", "adaptive" if entry.get("bound") is not None else "fixed")
    if default not in DEFAULTS:
        raise EdgeqError(
            f"'{where}': edgeq.info refine.default {_shown(default)} is not one of {', '.join(DEFAULTS)}"
        )
    default_k = _count(entry, "default_k", 1, num_rotations, where, default=min(4, num_rotations))
    cap = _count(entry, "max_rotations", 1, 64, where, default=num_rotations)
    bound = _bound(entry, "bound", where)
    cells = None
    c = entry.get("cells")
    if c is not None:
        if not isinstance(c, dict):
            raise EdgeqError(f"'{where}': edgeq.info refine.cells is {type(c).__name__}; expected an object")
        cov = c.get("coverage")
        if cov is not None and (isinstance(cov, bool) or not isinstance(cov, float) or not 0 < cov < 1):
            raise EdgeqError(
                f"'{where}': edgeq.info refine.cells.coverage {_shown(cov)} is not a fraction in (0, 1)"
            )
        cells = CellsEntry(
            model=_file_name(c.get("model"), "cells.model", where),
            sha256=_sha(c.get("sha256"), "cells.sha256", where),
            bound=_bound(c, "bound", where, required=True, prefix="cells."),  # type: ignore[arg-type]
            cap=_count(c, "cap", 1, 64, where, prefix="cells."),
            coverage=cov,
            states=_count(c, "states", 1, 10**7, where, prefix="cells.")
            if c.get("states") is not None
            else None,
            scenes=_count(c, "scenes", 1, 10**7, where, prefix="cells.")
            if c.get("scenes") is not None
            else None,
            windows_mean=_bound(c, "windows_mean", where, prefix="cells."),
            float_work_mean=_bound(c, "float_work_mean", where, prefix="cells."),
        )
    if default == "cells" and cells is None:
        raise EdgeqError(f"'{where}': edgeq.info refine.default is cells but the entry has no cells rule")
    return RefineEntry(name, sha, default, default_k, bound, cap, cells)


def beside(int8_path: Path, name: str, what: str) -> Path:
    """The regular file ``name`` in the INT8 file's folder, or a one-line error."""
    path = int8_path.parent / name
    try:
        st = os.stat(path)
    except OSError:
        raise EdgeqError(
            f"'{int8_path.name}' is refined by its {what} '{name}', which is missing beside it; deploy the "
            "files together, or run plain INT8 with refine=0 (--refine 0)"
        ) from None
    if not stat.S_ISREG(st.st_mode):
        raise EdgeqError(f"{what} '{name}' beside '{int8_path.name}' is not a regular file")
    if st.st_size > MAX_TWIN_BYTES:
        raise EdgeqError(
            f"{what} '{name}' is {st.st_size:,} bytes; a Q-network file is at most {MAX_TWIN_BYTES:,}"
        )
    return path


def check_sha(path: Path, sha: str, int8_name: str, what: str) -> None:
    from ...fileio import file_sha256

    if file_sha256(path, max_bytes=MAX_TWIN_BYTES) != sha:
        raise EdgeqError(
            f"{what} '{path.name}' is not the one '{int8_name}' was calibrated with (sha256 differs); "
            "put the matching file beside it, or run plain INT8 with refine=0 (--refine 0)"
        )


def graph_has_quant_nodes(path: Path) -> bool:
    """Whether an ONNX file's graph holds QuantizeLinear/DequantizeLinear nodes (their op type
    is stored as plain text in the protobuf; read in 16 MiB pieces, overlap kept)."""
    marker = b"DequantizeLinear"
    tail = b""
    with open(path, "rb") as f:
        while True:
            chunk = f.read(1 << 24)
            if not chunk:
                return False
            if marker in tail + chunk:
                return True
            tail = chunk[-len(marker) :]


def check_kind(path: Path, info: Dict[str, Any], where: str) -> None:
    """The file's precision label agrees with its graph (an fp32 graph labelled int8 is refused)."""
    if path.suffix.lower() != ".onnx":
        return
    precision = str(info.get("precision", "fp32"))
    has = graph_has_quant_nodes(path)
    if precision.startswith("int8") and not has:
        raise EdgeqError(
            f"'{where}' is labelled {precision} but its graph has no quantized nodes; re-run edgeq calibrate"
        )
    if precision == "fp32" and has:
        raise EdgeqError(f"'{where}' is labelled fp32 but its graph holds quantized nodes")


def same_spec(a: Any, b: Any, twin_name: str, int8_name: str) -> None:
    """The twin takes the same heightmaps as the INT8 file: the whole spec compared."""
    da, db = a.to_dict(), b.to_dict()
    diff = sorted(k for k in set(da) | set(db) if k != "extra" and da.get(k) != db.get(k))
    if diff:
        raise EdgeqError(
            f"float twin '{twin_name}' takes other heightmaps than '{int8_name}' ({', '.join(diff)} differ)"
        )


def read_cells_geometry(path: Path) -> Any:
    """The ``edgeq.cells`` geometry of a cells graph (ONNX Runtime reads the metadata)."""
    from ..onnx_meta import read_metadata_map
    from .cells import CellGeometry

    meta = read_metadata_map(path)
    text = meta.get("edgeq.cells")
    if not isinstance(text, str):
        raise EdgeqError(f"'{path.name}' is not an edgeq cells graph (no edgeq.cells metadata)")
    from ..bounds import json_text

    return CellGeometry.from_dict(json_text(text, f"{path.name} edgeq.cells"), path.name)


__all__ = [
    "CellsEntry",
    "RefineEntry",
    "beside",
    "check_kind",
    "check_sha",
    "read_cells_geometry",
    "refine_entry",
    "same_spec",
]
