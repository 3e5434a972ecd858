"""Digests of edgeq ONNX files: written at export and calibrate, verified at load. Torch- and onnx-free.

The digest is the SHA-256 of the serialized ``GraphProto`` (field 7 of ``ModelProto``: every
weight, i.e. every initializer, and the nodes) followed by every metadata entry but its own
(field 14, sorted by key, each key and value length-prefixed): the edgeq spec and ``edgeq.info``
with its refine record are covered like a weight, so a changed bound is refused as a changed
weight is. It is stored under the metadata key :data:`GRAPH_DIGEST_KEY`, read straight from the
file's protobuf wire format (a few dozen lines here), so the robot needs no onnx package. A file
without the key (made by another tool) is accepted with a notice; a file sealed over its graph
alone (edgeq before its metadata was covered) is accepted with a notice that its metadata is not.

Weights stored outside the file (ONNX external data: a tensor whose ``data_location`` is
EXTERNAL, its bytes at ``location`` / ``offset`` / ``length`` in a file beside the model) are
covered too: after the graph's bytes, the digest takes, for every external tensor in graph order
(initializers, sparse initializers, node attributes and subgraphs), its location, offset and
length and the SHA-256 of those bytes. A location outside the model's folder (absolute, ``..``)
is refused.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Set, Tuple, Union

from ..errors import EdgeqError

GRAPH_DIGEST_KEY = "edgeq.graph_sha256"
_GRAPH_FIELD = 7  # ModelProto.graph
_log = logging.getLogger("edgeq")
_noted: Set[str] = set()


def _note_once(path: Path, text: str) -> None:
    """Log ``text`` the first time this process opens the file at ``path``."""
    key = str(path.resolve())
    if key not in _noted:
        _noted.add(key)
        _log.warning(text)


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
    for field, wire, value in _fields(memoryview(data)):
        if field == _GRAPH_FIELD and wire == 2:
            return value
    raise ValueError("no graph")


def _fields(view: memoryview) -> Iterator[Tuple[int, int, Any]]:
    """(field, wire type, value) of one message: an int for varints, a memoryview for bytes."""
    i = 0
    while i < len(view):
        key, i = _varint(view, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(view, i)
        elif wire == 1:
            value, i = view[i : i + 8], i + 8
        elif wire == 5:
            value, i = view[i : i + 4], i + 4
        elif wire == 2:
            n, i = _varint(view, i)
            if i + n > len(view):
                raise ValueError("truncated field")
            value, i = view[i : i + n], i + n
        else:
            raise ValueError(f"wire type {wire}")
        if i > len(view):
            raise ValueError("truncated field")
        yield field, wire, value


# field numbers (onnx.proto3) of the messages that hold tensors
_GRAPH_NODE, _GRAPH_INIT, _GRAPH_SPARSE = 1, 5, 15
_NODE_ATTR = 5
_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS, _ATTR_SPARSE, _ATTR_SPARSES = 5, 6, 10, 11, 22, 23
_SPARSE_VALUES, _SPARSE_INDICES = 1, 2
_TENSOR_EXTERNAL, _TENSOR_LOCATION, _TENSOR_NAME = 13, 14, 8
_EXTERNAL = 1  # TensorProto.DataLocation.EXTERNAL
MAX_GRAPH_NESTING = 32  # subgraphs inside node attributes


def _external(tensor: memoryview) -> Optional[Dict[str, str]]:
    """A TensorProto's external-data entries (key -> value), or None when its data is inline."""
    entries: Dict[str, str] = {}
    location = 0
    for f, w, v in _fields(tensor):
        if f == _TENSOR_EXTERNAL and w == 2:
            kv = {ff: bytes(vv).decode("utf-8", "replace") for ff, ww, vv in _fields(v) if ww == 2}
            entries[kv.get(1, "")] = kv.get(2, "")
        elif f == _TENSOR_LOCATION and w == 0:
            location = v
        elif f == _TENSOR_NAME and w == 2:
            entries.setdefault("\0name", bytes(v).decode("utf-8", "replace"))
    if location != _EXTERNAL and not any(k != "\0name" for k in entries):
        return None
    return entries


def external_tensors(graph: memoryview, depth: int = 0) -> List[Dict[str, str]]:
    """Every external tensor of a serialized graph, in order (subgraphs included)."""
    if depth > MAX_GRAPH_NESTING:
        raise ValueError(f"subgraphs nested deeper than {MAX_GRAPH_NESTING} levels")
    out: List[Dict[str, str]] = []

    def tensor(v: memoryview) -> None:
        ext = _external(v)
        if ext is not None:
            out.append(ext)

    def sparse(v: memoryview) -> None:
        for f, w, x in _fields(v):
            if f in (_SPARSE_VALUES, _SPARSE_INDICES) and w == 2:
                tensor(x)

    for f, w, v in _fields(graph):
        if w != 2:
            continue
        if f == _GRAPH_INIT:
            tensor(v)
        elif f == _GRAPH_SPARSE:
            sparse(v)
        elif f == _GRAPH_NODE:
            for nf, nw, attr in _fields(v):
                if nf != _NODE_ATTR or nw != 2:
                    continue
                for af, aw, x in _fields(attr):
                    if aw != 2:
                        continue
                    if af in (_ATTR_T, _ATTR_TENSORS):
                        tensor(x)
                    elif af in (_ATTR_SPARSE, _ATTR_SPARSES):
                        sparse(x)
                    elif af in (_ATTR_G, _ATTR_GRAPHS):
                        out.extend(external_tensors(x, depth + 1))
    return out


def _external_bytes_digest(entry: Dict[str, str], folder: Path) -> bytes:
    """``location offset length sha256`` of one external tensor's bytes in ``folder``."""
    name = entry.get("\0name", "?")
    loc = entry.get("location", "")
    parts = Path(loc).parts
    if not loc or os.path.isabs(loc) or ".." in parts or "\0" in loc:
        raise ValueError(
            f"tensor '{name}' keeps its data at {loc!r}; accepted: a file inside the model's folder"
        )
    try:
        offset = int(entry.get("offset", "0") or 0)
        length = int(entry["length"]) if entry.get("length", "") != "" else -1
    except ValueError:
        raise ValueError(
            f"tensor '{name}': external offset/length {entry.get('offset')!r}/{entry.get('length')!r} are "
            "not whole numbers"
        ) from None
    path = folder / loc
    try:
        size = path.stat().st_size
        if offset < 0 or offset > size or (length >= 0 and offset + length > size):
            raise ValueError(
                f"tensor '{name}' needs bytes {offset}..{offset + max(length, 0)} of '{loc}', "
                f"which has {size}"
            )
        h = hashlib.sha256()
        with open(path, "rb") as f:
            f.seek(offset)
            left = size - offset if length < 0 else length
            while left > 0:
                chunk = f.read(min(left, 1 << 20))
                if not chunk:
                    break
                h.update(chunk)
                left -= len(chunk)
    except OSError as e:
        raise ValueError(
            f"tensor '{name}': cannot read its external data '{loc}': {e.strerror or e}"
        ) from None
    return f"{loc}\0{offset}\0{length}\0{h.hexdigest()}\0".encode()


_METADATA_FIELD = 14  # ModelProto.metadata_props (StringStringEntryProto: key 1, value 2)


def _metadata_entries(data: memoryview) -> List[Tuple[bytes, bytes]]:
    out = []
    for field, wire, value in _fields(data):
        if field == _METADATA_FIELD and wire == 2:
            kv = {f: bytes(v) for f, w, v in _fields(value) if w == 2}
            out.append((kv.get(1, b""), kv.get(2, b"")))
    return out


def model_sha256(
    data: Union[bytes, memoryview], folder: Optional[Union[str, Path]] = None, metadata: bool = True
) -> str:
    """The digest of a serialized model: its graph, then its external tensors' bytes (read from
    ``folder``, the model file's folder; a model with external data needs it), then (``metadata``)
    every metadata entry but the digest's own."""
    view = memoryview(data)
    graph = graph_bytes(view)
    h = hashlib.sha256(graph)
    external = external_tensors(graph)
    if external:
        if folder is None:
            raise ValueError("the model keeps weights in external data files; give the folder they are in")
        for entry in external:
            h.update(_external_bytes_digest(entry, Path(folder)))
    if metadata:
        own = GRAPH_DIGEST_KEY.encode()
        for key, value in sorted(e for e in _metadata_entries(view) if e[0] != own):
            h.update(b"meta%d:%s%d:%s" % (len(key), key, len(value), value))
    return h.hexdigest()


def seal(proto: Any, folder: Optional[Union[str, Path]] = None) -> str:
    """Store the digest in an ``onnx.ModelProto``'s metadata (replacing any); returns it.
    ``folder``: where the model's external data files are (only for a model that has some)."""
    digest = model_sha256(proto.SerializeToString(), folder)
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
        _note_once(
            path,
            f"note: '{path}' carries no weight digest ({GRAPH_DIGEST_KEY}); loaded without an "
            "integrity check",
        )
        return False
    try:
        data = path.read_bytes()
        actual = model_sha256(data, path.parent)
        graph_only = actual != stored and model_sha256(data, path.parent, metadata=False) == stored
    except ValueError as e:
        raise EdgeqError(f"'{path}' is not a well-formed ONNX file ({e})") from None
    if graph_only:
        _note_once(
            path,
            f"note: '{path}' was sealed over its weights only (an older edgeq): its metadata (spec, "
            "refine record) is not covered; export or calibrate it again to cover it",
        )
        return True
    if actual != stored:
        raise EdgeqError(
            f"'{path}' is corrupted: its weights or metadata do not match the digest stored when it was made "
            f"(sha256 {actual[:12]}... vs {str(stored)[:12]}...); export it again"
        )
    return True
