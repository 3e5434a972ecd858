"""Weight digests of edgeq ONNX files: written at export, verified at load. Torch- and onnx-free.

The digest is the SHA-256 of the serialized ``GraphProto`` (field 7 of ``ModelProto``: every
weight, i.e. every initializer, and the nodes), stored under the metadata key
:data:`GRAPH_DIGEST_KEY`, which lies outside the graph. It is read straight from the file's
protobuf wire format (a dozen lines here), so the robot needs no onnx package. A flipped byte in
any weight changes it; a file without the key (exported before digests, or by another tool) is
accepted with a notice.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any, Dict, Set, Tuple, Union

from ..errors import EdgeqError

GRAPH_DIGEST_KEY = "edgeq.graph_sha256"
_GRAPH_FIELD = 7  # ModelProto.graph
_log = logging.getLogger("edgeq")
_noted: Set[str] = set()


def _varint(data: memoryview, i: int) -> Tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(data):
            raise ValueError("truncated varint")
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def graph_bytes(data: Union[bytes, memoryview]) -> memoryview:
    """The serialized graph inside a serialized ``ModelProto`` (top-level field 7)."""
    view = memoryview(data)
    i = 0
    while i < len(view):
        key, i = _varint(view, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            _, i = _varint(view, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            n, i = _varint(view, i)
            if i + n > len(view):
                raise ValueError("truncated field")
            if field == _GRAPH_FIELD:
                return view[i : i + n]
            i += n
        else:
            raise ValueError(f"wire type {wire}")
    raise ValueError("no graph")


def graph_sha256(data: Union[bytes, memoryview]) -> str:
    return hashlib.sha256(graph_bytes(data)).hexdigest()


def seal(proto: Any) -> str:
    """Store the graph digest in an ``onnx.ModelProto``'s metadata (replacing any); returns it."""
    digest = graph_sha256(proto.SerializeToString())
    keep = [p for p in proto.metadata_props if p.key != GRAPH_DIGEST_KEY]
    del proto.metadata_props[:]
    for p in keep:
        entry = proto.metadata_props.add()
        entry.key, entry.value = p.key, p.value
    entry = proto.metadata_props.add()
    entry.key, entry.value = GRAPH_DIGEST_KEY, digest
    return digest


def verify(path: Union[str, Path], props: Dict[str, str]) -> bool:
    """Check the file's graph against its stored digest: True if verified, False if it has none
    (noted once per file); a mismatch is a one-line :class:`EdgeqError`."""
    path = Path(path)
    stored = props.get(GRAPH_DIGEST_KEY)
    if stored is None:
        key = str(path.resolve())
        if key not in _noted:
            _noted.add(key)
            _log.warning(f"note: '{path}' carries no weight digest ({GRAPH_DIGEST_KEY}); loaded without an integrity check")
        return False
    try:
        actual = graph_sha256(path.read_bytes())
    except ValueError as e:
        raise EdgeqError(f"'{path}' is not a well-formed ONNX file ({e})") from None
    if actual != stored:
        raise EdgeqError(
            f"'{path}' is corrupted: its weights do not match the digest stored at export "
            f"(sha256 {actual[:12]}... vs {str(stored)[:12]}...); export it again"
        )
    return True
