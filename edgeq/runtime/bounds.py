"""Ranges of the numbers edgeq takes, and parsers that stop at a limit. Torch-free, Python 3.8.

Every count, size, thread number, rate, window and smoothing parameter a user or a file gives is
checked here, once, before any work: a whole number within its documented range
(:func:`whole`), or a finite number within its range (:func:`finite`; NaN and inf are refused
wherever a finite value is meant). The ranges are listed in ``docs/robustness.md``.

:func:`json_text` parses JSON from a file (ONNX metadata, engine sidecars) with a size and a
nesting limit checked before the parser runs, so a hostile file ends in one line naming it and
the limit, never in a ``RecursionError``, a ``UnicodeDecodeError`` or an out-of-memory kill;
:func:`read_json_file` reads it through :func:`edgeq.fileio.read_regular` (regular files only,
opened without blocking, a size bound). :func:`parse_count` is the one parser of a whole number
given as text (an option, a ``NAME:refine=K`` suffix): ASCII digits only (``str.isdigit`` takes
``'²'``, which ``int`` refuses), at most as many digits as its upper bound has, so a 5000-digit
string is refused before any conversion. Error lines quote at most :data:`QUOTE_CHARS` characters
of a value (:func:`quote`).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any, Optional, Union

from ..errors import EdgeqError
from ..fileio import read_regular, shown

# -- the ranges (docs/robustness.md lists them) --------------------------------------------------
MAX_THREADS = 256  # backend intra-op threads (ONNX Runtime, OpenVINO, torch)
MAX_STATS_WINDOW = 1_000_000  # samples kept for percentiles (timings, loop figures)
MAX_STAMP = 1e12  # frame stamps: seconds on the loop's clock (|stamp| below ~31,700 years)
MAX_CUTOFF_HZ = 1e4  # One Euro min_cutoff / d_cutoff
MAX_BETA = 1e6  # One Euro beta
MAX_ANGLE_PERIOD = 360.0  # degrees
MAX_DEPTH_SCALE = 1e3  # camera depth scale (image units -> metres); 0.001 for millimetres
MAX_CAMERA_DEPTH_M = 100.0  # a camera depth pixel (after the scale), metres
#: pixels of a camera frame: 4096 x 4096 (a 4K frame is 8.3 MP, the largest industrial depth
#: cameras 5 MP); the heightmap's working arrays take about 100 bytes per valid pixel (1.7 GB here)
MAX_FRAME_PIXELS = 1 << 24
#: the share of heightmap cells a camera frame's points must fill before a decision is made on it:
#: 1 % of VPG's 224 x 224 grid is a 4.5 x 4.5 cm patch of its 44.8 cm table, about one block; a
#: frame that shows less (all NaN, all zero, a pose or an intrinsics off by orders of magnitude,
#: millimetres read as metres) shows no scene, and a decision on it is a decision on nothing
MIN_FRAME_CELLS = 0.01
#: per element of R R^T - I of a camera pose's rotation: lengths change by at most 0.05 %, 0.5 mm
#: at 1 m, a quarter of VPG's 2 mm cell (a pose printed with 4 decimals is within 1e-4)
POSE_TOLERANCE = 1e-3
#: the last rows of the pose (0 0 0 1) and of the intrinsics (0 0 1), and the intrinsics' skew and
#: K[1][0] relative to fx: at 1e-6 of fx a skew moves a pixel by 1e-3 px at 1000 rows
AFFINE_TOLERANCE = 1e-6
MAX_RUNS = 10_000  # evaluate: runs per scenario
MAX_RANDOM_SCENES = 100_000  # evaluate --random
MAX_ACTIONS = 10_000  # evaluate: actions per run; failures in a row
MAX_OBJECTS = 100  # blocks in a random scene
MAX_SEED = 2**32 - 1
MAX_JSON_BYTES = 1 << 20  # ONNX metadata values, engine sidecars
MAX_JSON_DEPTH = 32  # nesting of JSON objects and arrays
MAX_YAML_BYTES = 1 << 20  # a recipe file
MAX_YAML_DEPTH = 32  # nesting of a recipe's mappings and lists
MAX_YAML_NODES = 100_000  # nodes after alias expansion (a recipe has a few dozen)
MAX_JSON_DIGITS = 40  # digits of one JSON integer (every bound edgeq has fits in 20)
QUOTE_CHARS = 80  # characters of a bad value quoted in an error line

Number = Union[int, float]


def integer(value: Any) -> Optional[int]:
    """``value`` as an int when it is a whole number given as one (a Python int or a numpy
    integer such as ``np.int64(2)``; never a bool, a float or text), else None: the one test of
    "an int was given" behind every count, size and thread number edgeq takes."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return int(value)
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a runtime dependency
        return None
    return int(value) if isinstance(value, np.integer) else None


def whole(name: str, value: Any, lo: int, hi: int, unit: str = "") -> int:
    """``value`` (:func:`integer`: a Python or numpy integer) as an int in ``lo .. hi``; otherwise
    one line naming it and the range."""
    n = integer(value)
    if n is None or not lo <= n <= hi:
        what = f" {unit}" if unit else ""
        raise EdgeqError(
            f"{name} {quote(value)} is not accepted; expected a whole number {lo:,} .. {hi:,}{what}"
        )
    return n


def finite(
    name: str,
    value: Any,
    lo: Optional[float] = None,
    hi: Optional[float] = None,
    lo_open: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a finite float within ``[lo, hi]`` (``(lo, hi]`` when ``lo_open``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok:
        try:
            import numpy as np

            ok = isinstance(value, (np.integer, np.floating))
        except ImportError:  # pragma: no cover
            pass
    v = float(value) if ok else math.nan
    if ok and math.isfinite(v):
        if lo is not None and (v <= lo if lo_open else v < lo):
            ok = False
        if hi is not None and v > hi:
            ok = False
    else:
        ok = False
    if not ok:
        raise EdgeqError(f"{name} {value!r} is not accepted; expected {range_text(lo, hi, lo_open, unit)}")
    return v


def quote(value: Any, limit: int = QUOTE_CHARS) -> str:
    """``repr``-like quoting of a bad value for an error line, at most ``limit`` characters."""
    if isinstance(value, str):
        return shown(value, limit)
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 3]}... ({len(text):,} characters)"


_ASCII_DIGITS = frozenset("0123456789")


def parse_count(text: Any, name: str, lo: int, hi: int, unit: str = "") -> int:
    """A whole number ``lo .. hi`` given as text: optional surrounding spaces, ASCII digits only
    (no sign, no ``_``, no ``'²'``), at most as many digits as ``hi`` (plus leading zeros up to 8);
    otherwise one line naming ``name``, quoting at most :data:`QUOTE_CHARS` characters of it and
    saying what is accepted. Ints pass through :func:`whole`."""
    if integer(text) is not None:
        return whole(name, text, lo, hi, unit)
    what = f" {unit}" if unit else ""
    accepted = f"expected a whole number {lo:,} .. {hi:,}{what} in ASCII digits"
    if not isinstance(text, str):
        raise EdgeqError(f"{name} {quote(text)} is not accepted; {accepted}")
    digits = text.strip()
    if not digits or len(digits) > len(str(hi)) + 8 or not set(digits) <= _ASCII_DIGITS:
        raise EdgeqError(f"{name} {quote(text)} is not accepted; {accepted}")
    value = int(digits)
    if not lo <= value <= hi:
        raise EdgeqError(f"{name} {quote(text)} is not accepted; {accepted}")
    return value


def range_text(lo: Optional[float], hi: Optional[float], lo_open: bool = False, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"a finite number {'>' if lo_open else '>='} {lo:g} and <= {hi:g}{u}"
    if lo is not None:
        return f"a finite number {'>' if lo_open else '>='} {lo:g}{u}"
    if hi is not None:
        return f"a finite number <= {hi:g}{u}"
    return f"a finite number{u}"


# -- JSON from files -----------------------------------------------------------------------------
_TOKENS = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]', re.S)


def json_depth(text: str, limit: int) -> int:
    """Nesting depth of the arrays and objects in ``text`` (strings skipped), stopping past ``limit``."""
    depth = deepest = 0
    for m in _TOKENS.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif c in "]}":
            depth -= 1
    return deepest


class _LongNumber(Exception):
    """A JSON integer with more digits than any bound (converting it is quadratic in its length)."""


def _json_int(text: str) -> int:
    if len(text) > MAX_JSON_DIGITS + 1:
        raise _LongNumber(len(text.lstrip("-")))
    return int(text)


def json_text(
    data: Union[str, bytes], where: str, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """Parse JSON from ``where`` (a file, a metadata key) within a size and a nesting limit."""
    size = len(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    if size > max_bytes:
        raise EdgeqError(f"{where} is {size:,} bytes of JSON; accepted: at most {max_bytes:,}")
    if isinstance(data, bytes):
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError as e:
            raise EdgeqError(f"{where} is not UTF-8 text (byte {e.start}); expected UTF-8 JSON") from None
    if json_depth(data, max_depth) > max_depth:
        raise EdgeqError(f"{where} nests JSON deeper than {max_depth} levels; accepted: at most {max_depth}")
    try:
        return json.loads(data, parse_int=_json_int)
    except _LongNumber as e:
        raise EdgeqError(
            f"{where} holds a number of {e.args[0]:,} digits; accepted: at most {MAX_JSON_DIGITS}"
        ) from None
    except RecursionError:  # pragma: no cover - the depth check comes first
        raise EdgeqError(f"{where} nests JSON too deeply; accepted: at most {max_depth} levels") from None
    except ValueError as e:
        raise EdgeqError(f"{where} is not valid JSON: {e}") from None


def read_bounded(path: Any, where: Optional[str] = None, max_bytes: int = MAX_JSON_BYTES) -> bytes:
    """The bytes of a small file (a sidecar, a recipe, a record): :func:`edgeq.fileio.read_regular`
    (a regular file, never a FIFO waited on), refused in one line above ``max_bytes``."""
    return read_regular(path, where or shown(path), max_bytes)


def read_json_file(
    path: Any, where: Optional[str] = None, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """A JSON file read with :func:`json_text`'s limits (never more than ``max_bytes + 1`` read)."""
    where = where or shown(path)
    return json_text(read_bounded(path, where, max_bytes), where, max_bytes, max_depth)


# -- heightmaps --------------------------------------------------------------------------------
def max_heightmap_depth(workspace: Any) -> float:
    """The largest depth (m above zmin) a heightmap of ``workspace`` may hold: VPG's heightmaps
    hold heights inside the workspace (points above zmax are dropped); 10x its z extent (sensor
    noise, stacked clutter), at least 1 m. More can only be a unit mix-up (millimetres). The one
    rule for ``Runtime.step`` and for calibration / comparison data."""
    return max(10.0 * (float(workspace[2][1]) - float(workspace[2][0])), 1.0)


def depth_range_error(top: float, workspace: Any, where: str = "") -> str:
    """The one-line refusal of a heightmap whose depth max is ``top`` metres."""
    limit = max_heightmap_depth(workspace)
    extent = float(workspace[2][1]) - float(workspace[2][0])
    at = f"{where}: " if where else ""
    return (
        f"{at}depth max {top:.4g} m is not a height above the table in this workspace "
        f"(z extent {extent:g} m); accepted: 0 .. {limit:g} m (metres, not millimetres)"
    )
