"""The INT8 file's refine record and its file set (the float twin, the cells graph): one identity.

:class:`RefineRecord` (``refine`` in an INT8 file's ``edgeq.info``) names the float twin (a plain
file name in the INT8 file's folder and its sha256), the whole-rotation rule, the cells rule
(:class:`CellsRecord`) and the mode the file asks for. It is declared once
(:mod:`edgeq.runtime.records`): calibrate writes it with :meth:`RefineRecord.to_dict`, every reader
takes it back with :func:`refine_record`, strictly. The INT8 file's weight digest covers its
metadata, so the record cannot change without the file being refused as corrupted.

:func:`open_file_set` is the one place the files beside it are tied to it: sha256s as the record
(and the calibration) names them, the cells graph cut from that twin, its inputs the ones its
recorded geometry needs. Torch-free, Python 3.8.
"""

from __future__ import annotations

import dataclasses
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from ...errors import EdgeqError
from ..records import RecordError, Schema, declared, decode, encode, integer, number, record, text
from ..trt.cells_engine import blocks_per_rotation
from .cells import MAX_BLOCK, CellGeometry, CellPlan

MAX_BOUND = 1e6  # Q units; a Q map's span is ~1
MAX_ROTATIONS = 64
MAX_STATES = 10**7
MAX_TWIN_BYTES = 1 << 31  # 2 GiB: no Q-network twin is larger; checked before hashing
DEFAULTS = ("cells", "adaptive", "fixed")
#: What proposes in a refined step: the policy's INT8 copy, or a distilled draft network
#: (``edgeq distill``) whose file's refine record names the policy as its float twin.
PROPOSERS = ("int8", "draft")
DRAFT_SUFFIX = ".draft.onnx"  # the draft of policy ``P.onnx`` is ``P.draft.onnx`` beside it


def _matching(what: str, ok: Callable[[Any], bool]) -> Schema:
    """A string schema that accepts what ``ok`` says yes to."""

    def check(v: Any, key: str) -> Any:
        if not (isinstance(v, str) and ok(v)):
            raise RecordError(key, v, what)
        return v

    return Schema(what, check)


def _plain_name(v: str) -> bool:
    return (
        0 < len(v) <= 255 and not v.startswith(".") and not any(c in v for c in "/\\\x00") and v == v.strip()
    )


FILE_NAME = _matching("a plain file name in the INT8 file's folder", _plain_name)
SHA256 = _matching(
    "a sha256 hex digest (64 of 0-9a-f)", lambda v: len(v) == 64 and set(v) <= set("0123456789abcdef")
)
Q_DIFF = number(0.0, MAX_BOUND)
FRACTION = number(0.0, 1.0, lo_open=True, hi_open=True)
STATES = integer(1, MAX_STATES)


@dataclass(frozen=True)
class CellsRecord:
    """The cells rule of an INT8 file: its cells graph and the pixel rule fitted for it."""

    model: str = declared(FILE_NAME)
    sha256: str = declared(SHA256)
    bound: float = declared(Q_DIFF)  # the pixel gap a candidate may lie below the INT8 best
    cap: int = declared(integer(1, MAX_ROTATIONS))  # rotations considered, best INT8 score first
    block: Optional[int] = declared(integer(1, MAX_BLOCK), default=None)
    quantile: Optional[float] = declared(Q_DIFF, default=None)  # the gaps' conformal quantile
    margin: Optional[float] = declared(number(1.0, 100.0), default=None)  # bound = quantile x margin
    coverage: Optional[float] = declared(FRACTION, default=None)
    states: Optional[int] = declared(STATES, default=None)
    scenes: Optional[int] = declared(STATES, default=None)
    pixel_gap_p50: Optional[float] = declared(Q_DIFF, default=None)
    pixel_gap_p95: Optional[float] = declared(Q_DIFF, default=None)
    pixel_gap_max: Optional[float] = declared(Q_DIFF, default=None)
    #: cell blocks per step on the held-out states (bounded at open by what the plan can send)
    windows_mean: Optional[float] = declared(number(0.0, MAX_ROTATIONS * 4096.0**2), default=None)
    #: rotation-equivalents of float work per step on the held-out states
    float_work_mean: Optional[float] = declared(number(0.0, MAX_ROTATIONS), default=None)


@dataclass(frozen=True)
class RefineRecord:
    """The ``refine`` record of an INT8 file (module docstring)."""

    float_model: str = declared(FILE_NAME)
    float_sha256: str = declared(SHA256)
    format: int = declared(integer(1, 2), default=2)
    default: Optional[str] = declared(text(16, DEFAULTS), default=None)  # None: from the rules
    default_k: int = declared(integer(1, MAX_ROTATIONS), default=4)
    bound: Optional[float] = declared(Q_DIFF, default=None)  # the whole-rotation rule
    max_rotations: Optional[int] = declared(integer(1, MAX_ROTATIONS), default=None)
    coverage: Optional[float] = declared(FRACTION, default=None)
    bound_states: Optional[int] = declared(STATES, default=None)
    gap_max: Optional[float] = declared(Q_DIFF, default=None)
    rank_max: Optional[int] = declared(integer(0, MAX_ROTATIONS), default=None)
    gap_p50: Optional[float] = declared(Q_DIFF, default=None)
    gap_p95: Optional[float] = declared(Q_DIFF, default=None)
    cells: Optional[CellsRecord] = declared(record(CellsRecord), default=None)
    cells_refused: Optional[str] = declared(text(300), default=None)  # why the file has no cells rule
    proposer: Optional[str] = declared(text(16, PROPOSERS), default=None)  # None: int8

    def __post_init__(self) -> None:
        if self.default == "cells" and self.cells is None:
            raise EdgeqError("'default' is cells but the record has no cells rule")
        if self.default == "adaptive" and self.bound is None:
            raise EdgeqError("'default' is adaptive but the record has no rotation bound")

    @property
    def draft(self) -> bool:
        """Whether the record's file is a draft of the float twin (not its INT8 copy)."""
        return self.proposer == "draft"

    @property
    def default_word(self) -> str:
        """The mode the file asks for: ``default``, or what its rules allow (cells, adaptive, fixed)."""
        if self.default is not None:
            return self.default
        return "cells" if self.cells is not None else "adaptive" if self.bound is not None else "fixed"

    def to_dict(self) -> Dict[str, Any]:
        return encode(self)

    @classmethod
    def from_dict(cls, value: Any, where: str, num_rotations: int) -> RefineRecord:
        """``value`` read back (untrusted): one line naming ``where`` and the key otherwise."""
        rec: RefineRecord = decode(cls, value, f"{where} edgeq.info refine")
        for key in ("default_k", "max_rotations"):
            if (getattr(rec, key) or 0) > num_rotations:
                raise EdgeqError(
                    f"{where} edgeq.info refine: '{key}' is {getattr(rec, key)}; expected a whole number "
                    f"1 .. {num_rotations} (the model's rotations)"
                )
        return rec if rec.max_rotations is not None else dataclasses.replace(rec, max_rotations=num_rotations)


#: What an INT8 file without a refine record is.
NO_TWIN = "names no float twin (calibrated with refine=0 or by an older edgeq)"


def no_twin(where: str) -> EdgeqError:
    return EdgeqError(f"'{where}' {NO_TWIN}; re-run edgeq calibrate, or run plain INT8 with refine=0")


def refine_record(file_info: Any, where: str, num_rotations: int) -> Optional[RefineRecord]:
    """The file's refine record, checked (None: the file names no float twin)."""
    value = file_info.get("refine")
    if value is None:
        return None
    return RefineRecord.from_dict(value, f"'{where}'", num_rotations)


def draft_name(policy_name: str) -> str:
    """The file name of the draft of the policy file ``policy_name``."""
    return Path(policy_name).stem + DRAFT_SUFFIX


def draft_beside(model_path: Path, record: Optional[RefineRecord]) -> Path:
    """Where the policy's draft lies for ``model_path`` (it may be missing): beside it, named after
    the policy (an INT8 file's float twin, or the fp32 file itself)."""
    policy = record.float_model if record is not None else model_path.name
    return model_path.parent / draft_name(policy)


def draft_of(model_path: Path, file_info: Dict[str, Any], num_rotations: int) -> Path:
    """The draft file ``refine="draft"`` runs for ``model_path``: the file itself when it is a draft,
    else the policy's draft beside it (:func:`draft_beside`)."""
    rec = refine_record(file_info, model_path.name, num_rotations)
    if rec is not None and rec.draft:
        return model_path
    policy = rec.float_model if rec is not None else model_path.name
    name = draft_beside(model_path, rec).name
    if not (model_path.parent / name).is_file():
        raise EdgeqError(
            f"refine='draft' runs the draft '{name}' beside '{model_path.name}', and there is none: make "
            f"it with edgeq distill {policy} then edgeq calibrate {policy} --draft DRAFT.onnx"
        )
    return beside(model_path, name, "draft")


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


def _not_the_one(what: str, path: Path, int8_name: str, how: str) -> EdgeqError:
    return EdgeqError(
        f"{what} '{path.name}' is not the one '{int8_name}' was calibrated with ({how}); put the "
        "matching file beside it, or run plain INT8 with refine=0 (--refine 0)"
    )


@dataclass(frozen=True)
class FileSet:
    """An INT8 file's twin and cells graph, checked to be the ones it was calibrated with."""

    twin: Path
    cells: Optional[Path] = None
    geometry: Optional[CellGeometry] = None


def open_file_set(int8_path: Path, file_info: Dict[str, Any], spec: Any, with_cells: bool) -> FileSet:
    """The INT8 file's float twin (and, ``with_cells``, its cells graph), checked as one identity
    (module docstring); one line naming the file that does not belong otherwise."""
    from ...fileio import file_sha256

    int8_path = Path(int8_path)
    where = int8_path.name
    rec = refine_record(file_info, where, spec.num_rotations)
    if rec is None:
        raise no_twin(where)
    twin = beside(int8_path, rec.float_model, "float twin")
    twin_sha = file_sha256(twin, max_bytes=MAX_TWIN_BYTES)
    if twin_sha != rec.float_sha256:
        raise _not_the_one("float twin", twin, where, "sha256 differs from its refine record")
    calibration = file_info.get("calibration")
    calibrated = calibration.get("fp32_sha256") if isinstance(calibration, dict) else None
    if calibrated is not None and calibrated != twin_sha and not rec.draft:  # a draft's: its own fp32
        raise _not_the_one(
            "float twin", twin, where, "sha256 differs from the fp32 file it was calibrated from"
        )
    if not with_cells or rec.cells is None:
        return FileSet(twin)
    c = rec.cells
    cells = beside(int8_path, c.model, "cells graph")
    if file_sha256(cells, max_bytes=MAX_TWIN_BYTES) != c.sha256:
        raise _not_the_one("cells graph", cells, where, "sha256 differs from its refine record")
    geo, info = read_cells_graph(cells)
    if c.block is not None and c.block != geo.block:
        raise _not_the_one("cells graph", cells, where, f"its block is {geo.block}, the record's {c.block}")
    if info.get("twin_sha256") != twin_sha:
        raise _not_the_one("cells graph", cells, where, f"it was cut from another twin than '{twin.name}'")
    if geo.input_size != spec.input_size or geo.output_size != spec.output_size:
        raise EdgeqError(
            f"cells graph '{cells.name}' is for {geo.input_size}-pixel inputs and {geo.output_size} "
            f"cells; '{where}' has {spec.input_size} and {spec.output_size}"
        )
    most = min(c.cap, spec.num_rotations) * blocks_per_rotation(geo)
    if c.windows_mean is not None and c.windows_mean > most:
        raise EdgeqError(
            f"'{where}' edgeq.info refine: 'cells.windows_mean' is {c.windows_mean:g}; expected at most "
            f"{most} (the cell blocks its plan can send in one step)"
        )
    return FileSet(twin, cells, geo)


def read_cells_graph(path: Path) -> Any:
    """(geometry, ``edgeq.info``) of a cells graph, its inputs checked against what the geometry's
    plan feeds (names and fixed dimensions), so a wrong graph is refused at open, not at a step."""
    from ..bounds import json_text
    from ..onnx_meta import _metadata, _session

    sess = _session(path)
    meta = _metadata(sess, path)
    text_ = meta.get("edgeq.cells")
    if not isinstance(text_, str):
        raise EdgeqError(f"'{path.name}' is not an edgeq cells graph (no edgeq.cells metadata)")
    geo = CellGeometry.from_dict(json_text(text_, f"{path.name} edgeq.cells"), path.name)
    info = json_text(meta.get("edgeq.info", "{}"), f"{path.name} edgeq.info")
    plan = CellPlan(geo)
    want = {"crops": (None, geo.layers[0].c_in, plan.crop, plan.crop)}
    for li in plan.masked:
        want[f"mask{li}_rows"] = (None, 1, plan.sides[li], 1)
        want[f"mask{li}_cols"] = (None, 1, 1, plan.sides[li])
    got = {i.name: tuple(i.shape) for i in sess.get_inputs()}
    fits = set(got) == set(want) and all(
        len(got[n]) == 4
        and all(w is None or g == w or not isinstance(g, int) for g, w in zip(got[n], want[n]))
        for n in want
    )
    if not fits:
        shown = ", ".join(f"{n} {list(s)}" for n, s in sorted(got.items()))[:200]
        raise EdgeqError(
            f"cells graph '{path.name}' takes {shown}; its recorded geometry (block {geo.block}, crop "
            f"{plan.crop}) needs {', '.join(sorted(want))}: make it again with edgeq calibrate"
        )
    return geo, info if isinstance(info, dict) else {}


def check_kind(path: Path, info: Dict[str, Any], where: str) -> None:
    """The file's precision label agrees with its graph (an fp32 graph labelled int8 is refused):
    an ONNX graph holds QuantizeLinear/DequantizeLinear nodes exactly when it is quantized (the op
    type is plain text in the protobuf; read in 16 MiB pieces, overlap kept)."""
    if path.suffix.lower() != ".onnx":
        return
    marker, tail, has = b"DequantizeLinear", b"", False
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            if marker in tail + chunk:
                has = True
                break
            tail = chunk[-len(marker) :]
    precision = str(info.get("precision", "fp32"))
    if precision.startswith("int8") and not has:
        raise EdgeqError(
            f"'{where}' is labelled {precision} but its graph has no quantized nodes; re-run edgeq calibrate"
        )
    if precision == "fp32" and has:
        raise EdgeqError(f"'{where}' is labelled fp32 but its graph holds quantized nodes")


def same_spec(a: Any, b: Any, twin_name: str, int8_name: str, draft: bool = False) -> None:
    """The twin takes the same heightmaps as the INT8 file: the whole spec compared (a draft's
    architecture is its own: the rest must match)."""
    da, db = a.to_dict(), b.to_dict()
    skip = ("extra", "arch") if draft else ("extra",)
    diff = sorted(k for k in set(da) | set(db) if k not in skip and da.get(k) != db.get(k))
    if diff:
        raise EdgeqError(
            f"float twin '{twin_name}' takes other heightmaps than '{int8_name}' ({', '.join(diff)} differ)"
        )
