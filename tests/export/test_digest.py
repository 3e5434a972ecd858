"""Exported ONNX files carry a digest of their graph (every weight) and metadata, verified at every load."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest

from edgeq.errors import EdgeqError
from edgeq.export import export_onnx
from edgeq.models.checkpoint import init_checkpoint
from edgeq.runtime.digest import GRAPH_DIGEST_KEY, model_sha256, verify
from edgeq.runtime.onnx_meta import read_metadata_map, read_spec


def _reference(proto: onnx.ModelProto) -> str:
    """hashlib over the graph as onnx itself serializes it, then every other metadata entry."""
    import hashlib

    h = hashlib.sha256(proto.graph.SerializeToString())
    for e in sorted((p.key, p.value) for p in proto.metadata_props if p.key != GRAPH_DIGEST_KEY):
        k, v = e[0].encode(), e[1].encode()
        h.update(b"meta" + str(len(k)).encode() + b":" + k + str(len(v)).encode() + b":" + v)
    return h.hexdigest()


def test_export_digest_verified_and_flip_refused(tmp_path: Path) -> None:
    out = export_onnx(init_checkpoint(tmp_path / "c.pt", "fcn-80-3l"), tmp_path / "m.onnx").path
    props = read_metadata_map(out)
    proto = onnx.load(str(out))
    assert props[GRAPH_DIGEST_KEY] == _reference(proto)
    assert props[GRAPH_DIGEST_KEY] == model_sha256(out.read_bytes()) and verify(out, props)
    read_spec(out)
    raw = bytearray(out.read_bytes())
    weight = max(proto.graph.initializer, key=lambda t: len(t.raw_data)).raw_data
    raw[bytes(raw).find(weight) + 1000] ^= 0x01  # one bit of one weight
    flipped = tmp_path / "flipped.onnx"
    flipped.write_bytes(bytes(raw))
    with pytest.raises(EdgeqError, match="is corrupted"):
        read_spec(flipped)


def test_a_changed_metadata_value_is_refused_like_a_weight(tmp_path: Path) -> None:
    """One character of edgeq.info changed in place (same length, so the protobuf stays valid)."""
    out = export_onnx(init_checkpoint(tmp_path / "c.pt", "fcn-80-3l"), tmp_path / "m.onnx").path
    info = read_metadata_map(out)["edgeq.info"]
    assert '"fp32"' in info
    raw = out.read_bytes()
    assert raw.count(info.encode()) == 1
    edited = json.loads(info.replace('"fp32"', '"fp33"'))
    assert edited["precision"] == "fp33"
    bad = tmp_path / "edited.onnx"
    bad.write_bytes(raw.replace(info.encode(), info.replace('"fp32"', '"fp33"').encode()))
    with pytest.raises(EdgeqError, match="is corrupted"):
        verify(bad, read_metadata_map(bad))


def test_a_file_sealed_over_its_graph_only_is_accepted_with_a_note(tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    import hashlib

    out = export_onnx(init_checkpoint(tmp_path / "c.pt", "fcn-80-3l"), tmp_path / "m.onnx").path
    proto = onnx.load(str(out))
    for e in proto.metadata_props:
        if e.key == GRAPH_DIGEST_KEY:
            e.value = hashlib.sha256(proto.graph.SerializeToString()).hexdigest()
    old = tmp_path / "old.onnx"
    onnx.save(proto, str(old))
    with caplog.at_level("WARNING", logger="edgeq"):
        assert verify(old, read_metadata_map(old)) is True
    assert "metadata (spec, refine record) is not covered" in caplog.text
