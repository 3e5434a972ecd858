"""The one reader of the JSON files edgeq writes and reads back, and their schemas.

Every record edgeq reads back (autotune cache entries, the metadata blocks of its model files,
study and trial records, reports) is untrusted: a user, another checkout or a crash may have
left anything there. :func:`read_record` reads it in three bounded steps:

1. :func:`edgeq.fileio.read_regular`: a regular file only (opened with ``O_NONBLOCK`` and checked
   with ``fstat`` before reading, so a FIFO is refused at once, never waited on), at most
   ``max_bytes``;
2. :func:`edgeq.runtime.bounds.json_text`: UTF-8 JSON, nesting at most ``max_depth`` levels
   (checked before the parser runs: a 30,000-deep nesting is one line, not a RecursionError),
   integers of at most 40 digits;
3. a schema (:class:`Schema` and its builders :func:`integer`, :func:`number`, :func:`text`,
   :func:`boolean`, :func:`array`, :func:`obj`, :func:`mapping`, :func:`nullable`,
   :func:`json_value`): types and ranges, finite floats, bounded ints, a bool is not an int,
   bounded lengths. The first problem is one :class:`EdgeqError` naming the key
   (``'measured.openvino.median_ms' is 1e-300; expected a finite number >= 0.001 ...``).

:func:`check_record` applies a schema to a value already parsed (an ONNX metadata block).

A record with a fixed set of fields is declared once, as a frozen dataclass whose fields say
their schema, and that one declaration is both its writer and its reader::

    @dataclass(frozen=True)
    class Timing:
        median_ms: float = declared(number(0.001, 1e7))
        rounds: int = declared(integer(1, 1000))
        note: Optional[str] = declared(text(200), default=None)  # may be missing

    decode(Timing, {"median_ms": 2.5, "rounds": 7}, "cache entry 'x.json'")  # -> Timing(...)
    encode(Timing(2.5, 7))  # -> {"median_ms": 2.5, "rounds": 7}: None fields left out

:func:`decode` refuses a missing required field, a field the class does not declare and every
value its schema refuses, in one line naming the key; a field whose type is another declared
record is written ``declared(record(Inner))``; the class's ``__post_init__`` may add the checks
that tie fields together (an :class:`EdgeqError`, prefixed with ``where`` like the others).
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from ..errors import EdgeqError
from ..fileio import PathLike, read_regular, shown
from .bounds import MAX_JSON_BYTES, MAX_JSON_DEPTH, json_text, quote

Check = Callable[[Any, str], Any]


class Schema:
    """A check of one JSON value: ``check(value, key) -> value`` (converted: ints of a number
    field become floats), raising :class:`RecordError` naming ``key``; ``what`` says what is accepted."""

    def __init__(self, what: str, check: Check) -> None:
        self.what = what
        self._check = check

    def check(self, value: Any, key: str = "") -> Any:
        return self._check(value, key)


class RecordError(EdgeqError):
    """A record that does not fit its schema; ``key`` is the dotted path of the bad value."""

    def __init__(self, key: str, value: Any, what: str) -> None:
        at = f"'{key}' is" if key else "the record is"
        super().__init__(f"{at} {_show(value)}; expected {what}")
        self.key = key


def _show(value: Any) -> str:
    if isinstance(value, (dict, list)):
        return (
            f"a JSON {'object' if isinstance(value, dict) else 'array'} of {len(value):,} entries"
            if len(repr(value)) > 80
            else quote(value)
        )
    if value is None:
        return "null"
    return quote(value)


def _sub(key: str, part: Any) -> str:
    if isinstance(part, int):
        return f"{key}[{part}]"
    return f"{key}.{part}" if key else str(part)


def _fail(value: Any, key: str, what: str) -> Any:
    raise RecordError(key, value, what)


def integer(lo: int, hi: int) -> Schema:
    """A JSON integer (not a bool, not 2.0) within ``lo .. hi``."""
    what = f"a whole number {lo:,} .. {hi:,}"

    def check(v: Any, key: str) -> Any:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            _fail(v, key, what)
        return v

    return Schema(what, check)


def number(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Schema:
    """A finite JSON number (int or float, not a bool) within ``[lo, hi]`` (an end left out when
    ``lo_open`` / ``hi_open``); returned as a float."""
    what = f"a finite number {'>' if lo_open else '>='} {lo:g} and {'<' if hi_open else '<='} {hi:g}"

    def check(v: Any, key: str) -> Any:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(v, key, what)
        f = float(v) if not isinstance(v, int) or abs(v) < 2**1000 else math.inf
        if not math.isfinite(f) or (f <= lo if lo_open else f < lo) or (f >= hi if hi_open else f > hi):
            _fail(v, key, what)
        return f

    return Schema(what, check)


def text(max_len: int = 1000, choices: Optional[Sequence[str]] = None, nonempty: bool = False) -> Schema:
    """A JSON string of at most ``max_len`` characters (one of ``choices`` when given)."""
    what = (
        f"one of {', '.join(choices)}"
        if choices is not None
        else f"a {'non-empty ' if nonempty else ''}string of at most {max_len:,} characters"
    )

    def check(v: Any, key: str) -> Any:
        if (
            not isinstance(v, str)
            or len(v) > max_len
            or (nonempty and not v.strip())
            or (choices is not None and v not in choices)
        ):
            _fail(v, key, what)
        return v

    return Schema(what, check)


def boolean() -> Schema:
    def check(v: Any, key: str) -> Any:
        if not isinstance(v, bool):
            _fail(v, key, "true or false")
        return v

    return Schema("true or false", check)


def nullable(inner: Schema) -> Schema:
    """``null`` or what ``inner`` accepts."""
    what = f"null or {inner.what}"

    def check(v: Any, key: str) -> Any:
        if v is None:
            return None
        try:
            return inner.check(v, key)
        except RecordError as e:
            if e.key == key:  # this value itself, not one inside it
                raise RecordError(key, v, what) from None
            raise

    return Schema(what, check)


def array(item: Schema, max_len: int, min_len: int = 0) -> Schema:
    """A JSON array of ``min_len .. max_len`` items, each checked by ``item``."""
    what = f"an array of {min_len:,} .. {max_len:,} items ({item.what})"

    def check(v: Any, key: str) -> Any:
        if not isinstance(v, list) or not min_len <= len(v) <= max_len:
            _fail(v, key, what)
        return [item.check(x, _sub(key, i)) for i, x in enumerate(v)]

    return Schema(what, check)


def obj(fields: Dict[str, Schema], optional: Iterable[str] = (), extra: bool = True) -> Schema:
    """A JSON object with ``fields`` (each checked; those in ``optional`` may be missing). Keys
    not in ``fields`` are kept unchecked when ``extra`` (a newer edgeq's additions), else refused."""
    opt = frozenset(optional)
    what = "an object with " + (", ".join(fields) or "no fields")

    def check(v: Any, key: str) -> Any:
        if not isinstance(v, dict):
            _fail(v, key, what)
        out = dict(v) if extra else {}
        for name, schema in fields.items():
            if name not in v:
                if name in opt:
                    continue
                raise EdgeqError(f"'{_sub(key, name)}' is missing; expected {schema.what}")
            out[name] = schema.check(v[name], _sub(key, name))
        if not extra:
            unknown = sorted(str(k) for k in v if k not in fields)
            if unknown:
                raise EdgeqError(
                    f"'{_sub(key, unknown[0])}' is not a field of this record; "
                    f"expected only {', '.join(fields)}"
                )
        return out

    return Schema(what, check)


def mapping(value: Schema, max_len: int, key_schema: Optional[Schema] = None, min_len: int = 0) -> Schema:
    """A JSON object used as a map: ``min_len .. max_len`` entries, keys checked by ``key_schema``
    (default: strings of at most 200 characters), values by ``value``."""
    keys = key_schema or text(200)
    what = f"an object of {min_len:,} .. {max_len:,} entries ({value.what})"

    def check(v: Any, key: str) -> Any:
        if not isinstance(v, dict) or not min_len <= len(v) <= max_len:
            _fail(v, key, what)
        return {keys.check(k, _sub(key, k)): value.check(x, _sub(key, k)) for k, x in v.items()}

    return Schema(what, check)


def json_value(max_items: int = 100_000) -> Schema:
    """Any JSON value (its nesting is already bounded by the reader) with at most ``max_items``
    values in all; numbers finite."""
    what = f"a JSON value of at most {max_items:,} entries with finite numbers"

    def check(v: Any, key: str) -> Any:
        count = 0
        stack: List[Tuple[Any, str]] = [(v, key)]
        while stack:
            x, at = stack.pop()
            count += 1
            if count > max_items:
                _fail(v, key, what)
            if isinstance(x, dict):
                stack.extend((y, _sub(at, k)) for k, y in x.items())
            elif isinstance(x, list):
                stack.extend((y, _sub(at, i)) for i, y in enumerate(x))
            elif isinstance(x, float) and not math.isfinite(x):
                _fail(x, at, "a finite number")
        return v

    return Schema(what, check)


def declared(schema: Schema, **options: Any) -> Any:
    """A dataclass field read back through ``schema`` (``options``: those of
    :func:`dataclasses.field`, e.g. ``default=None`` for a field that may be missing)."""
    return dataclasses.field(metadata={"schema": schema}, **options)


def record(cls: Any) -> Schema:
    """The schema of a dataclass declared with :func:`declared`: a JSON object with only its
    fields (those with a default may be missing; an explicit null is refused), returned as an
    instance of ``cls``."""
    fields = dataclasses.fields(cls)
    inner = obj(
        {f.name: f.metadata["schema"] for f in fields},
        optional=[f.name for f in fields if f.default is not dataclasses.MISSING],
        extra=False,
    )

    def check(v: Any, key: str) -> Any:
        return cls(**inner.check(v, key))

    return Schema(inner.what, check)


def decode(cls: Any, value: Any, where: str) -> Any:
    """``value`` (parsed JSON, untrusted) as a ``cls`` record, or one line naming ``where`` and the key."""
    return check_record(value, record(cls), where)


def encode(rec: Any) -> Dict[str, Any]:
    """A declared record as a JSON object: its fields, records within it encoded too, None left out."""
    out: Dict[str, Any] = {}
    for f in dataclasses.fields(rec):
        v = getattr(rec, f.name)
        if v is not None:
            out[f.name] = encode(v) if dataclasses.is_dataclass(v) else v
    return out


def check_record(value: Any, schema: Schema, where: str) -> Any:
    """``value`` checked by ``schema``; a problem is one line ``<where>: '<key>' is ...``."""
    try:
        return schema.check(value, "")
    except EdgeqError as e:
        raise EdgeqError(f"{where}: {e}") from None


def read_record(
    path: PathLike,
    schema: Schema,
    where: Optional[str] = None,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
) -> Any:
    """Read the JSON record at ``path`` (a regular file, at most ``max_bytes``, nesting at most
    ``max_depth``) and check it against ``schema`` (module docstring); one line naming the file
    (and the key) otherwise."""
    where = where or shown(path)
    data = read_regular(path, where, max_bytes)
    return check_record(json_text(data, where, max_bytes, max_depth), schema, where)


__all__ = [
    "RecordError",
    "Schema",
    "array",
    "boolean",
    "check_record",
    "declared",
    "decode",
    "encode",
    "integer",
    "json_value",
    "mapping",
    "nullable",
    "number",
    "obj",
    "read_record",
    "record",
    "text",
]
