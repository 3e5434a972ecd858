"""The INT8 file's refine entry and the user's refine value are untrusted input: every bad value
is one line naming the key (or the value), never a traceback or a silent coercion."""

from __future__ import annotations

import json
import shutil

import pytest

from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.runtime.refine import Mode, Request, parse_request, refine_entry

GOOD = {
    "float_model": "m.onnx",
    "float_sha256": "a" * 64,
    "default": "adaptive",
    "bound": 0.1,
    "max_rotations": 4,
}


@pytest.mark.parametrize(
    "value, want",
    [
        ("auto", Request("auto")),
        ("cells", Request("cells")),
        ("twin", Request("twin")),
        ("adaptive", Request("adaptive")),
        ("0", Request("off")),
        (0, Request("off")),
        ("off", Request("off")),
        (4, Request("fixed", 4)),
        (" 16 ", Request("fixed", 16)),
    ],
)
def test_parse_request(value, want) -> None:  # type: ignore[no-untyped-def]
    assert parse_request(value, 16) == want


@pytest.mark.parametrize("value", ["²", "٣", "1" * 5000, "17", -1, 2.5, True, None, "nan", "4.0", "x" * 300])
def test_parse_request_refuses_in_one_short_line(value) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError, match="refine") as e:
        parse_request(value, 16)
    text = str(e.value)
    assert "\n" not in text and len(text) < 220 and "0 .. 16" in text


@pytest.mark.parametrize(
    "key, value, says",
    [
        ("default_k", "abc", "refine.default_k 'abc' is not a whole number 1 .. 16"),
        ("default_k", [1], "refine.default_k [1]"),
        ("default_k", None, "refine.default_k None"),
        ("default_k", 2.7, "refine.default_k 2.7"),
        ("bound", 10**400, "refine.bound"),
        ("bound", -0.1, "refine.bound -0.1"),
        ("bound", True, "refine.bound True"),
        ("float_model", "../elsewhere/m.onnx", "not a plain file name"),
        ("float_model", "/abs/m.onnx", "not a plain file name"),
        ("float_model", "a\x00b.onnx", "not a plain file name"),
        ("float_model", ".hidden.onnx", "not a plain file name"),
        ("float_sha256", "xyz", "not a sha256 hex digest"),
        ("default", "sometimes", "refine.default 'sometimes' is not one of cells, adaptive, fixed"),
        ("max_rotations", 0, "refine.max_rotations 0"),
        ("cells", "yes", "refine.cells is str"),
        (
            "cells",
            {"model": "c.onnx", "sha256": "b" * 64, "bound": 1e-300 * 0, "cap": 99},
            "refine.cells.cap 99",
        ),
        (
            "cells",
            {"model": "c.onnx", "sha256": "b" * 64, "bound": float("inf"), "cap": 2},
            "refine.cells.bound inf",
        ),
    ],
)
def test_a_bad_refine_entry_is_one_line_naming_the_key(key, value, says) -> None:  # type: ignore[no-untyped-def]
    entry = dict(GOOD, **{key: value})
    if key == "default_k" and value is None:
        entry["default_k"] = None
    with pytest.raises(EdgeqError) as e:
        refine_entry({"refine": entry}, "x.int8.onnx", 16)
    assert says in str(e.value) and "\n" not in str(e.value) and "'x.int8.onnx'" in str(e.value)


def test_a_good_entry_gives_its_modes() -> None:
    e = refine_entry(
        {
            "refine": dict(
                GOOD,
                cells={
                    "model": "m.cells.onnx",
                    "sha256": "b" * 64,
                    "bound": 0.03,
                    "cap": 3,
                    "states": 100,
                    "scenes": 50,
                },
                default="cells",
            )
        },
        "x",
        16,
    )
    assert e is not None
    assert e.mode("auto", 0, 16, "x") == Mode("cells", bound=0.03, cap=3)
    assert e.mode("adaptive", 0, 16, "x") == Mode("rotations", k=4, bound=0.1)
    assert e.mode("fixed", 2, 16, "x") == Mode("rotations", k=2)
    assert (
        Mode("cells", bound=0.03, cap=3).label == "cells" and Mode("rotations", k=2).label == "rotations k=2"
    )
    old = refine_entry({"refine": GOOD}, "x", 16)  # a file of the previous wave: no cells rule
    assert (
        old is not None
        and old.cells is None
        and old.mode("auto", 0, 16, "x") == Mode("rotations", k=4, bound=0.1)
    )
    with pytest.raises(EdgeqError, match="has no cells rule"):
        old.mode("cells", 0, 16, "x")


def test_an_fp32_graph_labelled_int8_is_refused(onnx_path, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The twin named correctly, but the 'INT8' file is an fp32 graph under an int8 label."""
    onnx = pytest.importorskip("onnx")
    from edgeq.runtime import Runtime

    proto = onnx.load(str(onnx_path))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["precision"] = "int8-qdq"
            info["refine"] = {
                "float_model": "twin.onnx",
                "float_sha256": file_sha256(onnx_path),
                "default": "fixed",
                "default_k": 2,
            }
            e.value = json.dumps(info)
    onnx.save(proto, str(tmp_path / "fake.int8.onnx"))
    shutil.copy(onnx_path, tmp_path / "twin.onnx")
    with pytest.raises(EdgeqError) as e:
        Runtime(tmp_path / "fake.int8.onnx", backend="ort-fp32", refine=2)
    assert "\n" not in str(e.value)
    assert "labelled int8-qdq but its graph has no quantized nodes" in str(e.value) or "int8" in str(e.value)
