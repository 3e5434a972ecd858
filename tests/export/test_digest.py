"""Exported ONNX files carry a digest of their graph (every weight), verified at every load."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest

from edgeq.errors import EdgeqError
from edgeq.export import export_onnx
from edgeq.models.checkpoint import init_checkpoint
from edgeq.runtime.digest import GRAPH_DIGEST_KEY, graph_sha256, verify
from edgeq.runtime.onnx_meta import read_metadata_map, read_spec


def test_export_digest_verified_and_flip_refused(tmp_path: Path) -> None:
    out = export_onnx(init_checkpoint(tmp_path / "c.pt", "fcn-80-3l"), tmp_path / "m.onnx").path
    props = read_metadata_map(out)
    proto = onnx.load(str(out))
    # independent reference: hashlib over the graph as onnx itself serializes it
    import hashlib

    assert props[GRAPH_DIGEST_KEY] == hashlib.sha256(proto.graph.SerializeToString()).hexdigest()
    assert props[GRAPH_DIGEST_KEY] == graph_sha256(out.read_bytes()) and verify(out, props)
    read_spec(out)
    raw = bytearray(out.read_bytes())
    weight = max(proto.graph.initializer, key=lambda t: len(t.raw_data)).raw_data
    raw[bytes(raw).find(weight) + 1000] ^= 0x01  # one bit of one weight
    flipped = tmp_path / "flipped.onnx"
    flipped.write_bytes(bytes(raw))
    with pytest.raises(EdgeqError, match="is corrupted"):
        read_spec(flipped)
