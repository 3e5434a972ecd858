"""The INT8 file's refine record and the user's refine value are untrusted input: every bad value
is one line naming the key (or the value), never a traceback or a silent coercion; the record is
one declaration, written and read back by the same class."""

from __future__ import annotations

import json
import shutil

import pytest

from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.runtime.refine import (
    CellsRecord,
    Mode,
    ModelFile,
    RefineRecord,
    Request,
    parse_request,
    refine_record,
    resolve,
)

GOOD = {
    "float_model": "m.onnx",
    "float_sha256": "a" * 64,
    "default": "adaptive",
    "bound": 0.1,
    "max_rotations": 4,
}
FILE = ModelFile("x", 16, "int8-qdq")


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
        (Request("fixed", 3), Request("fixed", 3)),  # parsed once: a Request passes as it is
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


def test_parse_request_without_the_model_leaves_k_to_resolve() -> None:
    """Where the model is not known yet (a recipe, the CLI), the word is parsed once; the model's K
    bounds it when the mode is resolved."""
    req = parse_request("12")
    assert req == Request("fixed", 12)
    with pytest.raises(EdgeqError, match="0 .. 8"):
        resolve(req, RefineRecord.from_dict(GOOD, "x", 16), ModelFile("x", 8, "int8-qdq"))


@pytest.mark.parametrize(
    "key, value, says",
    [
        ("default_k", "abc", "'default_k' is 'abc'; expected a whole number 1 .. 64"),
        ("default_k", [1], "'default_k' is [1]"),
        ("default_k", None, "'default_k' is null"),
        ("default_k", 2.7, "'default_k' is 2.7"),
        ("default_k", 17, "'default_k' is 17; expected a whole number 1 .. 16"),
        ("bound", 10**400, "'bound' is"),
        ("bound", -0.1, "'bound' is -0.1"),
        ("bound", True, "'bound' is True"),
        ("float_model", "../elsewhere/m.onnx", "expected a plain file name"),
        ("float_model", "/abs/m.onnx", "plain file name"),
        ("float_model", "a\x00b.onnx", "plain file name"),
        ("float_model", ".hidden.onnx", "plain file name"),
        ("float_sha256", "xyz", "sha256 hex digest"),
        ("default", "sometimes", "'default' is 'sometimes'; expected one of cells, adaptive, fixed"),
        ("max_rotations", 0, "'max_rotations' is 0"),
        ("surprise", 1, "'surprise' is not a field of this record"),
        ("cells", "yes", "'cells' is 'yes'"),
        (
            "cells",
            {"model": "c.onnx", "sha256": "b" * 64, "bound": 1e-300 * 0, "cap": 99},
            "'cells.cap' is 99",
        ),
        (
            "cells",
            {"model": "c.onnx", "sha256": "b" * 64, "bound": float("inf"), "cap": 2},
            "'cells.bound' is inf",
        ),
        (
            "cells",
            {"model": "c.onnx", "sha256": "b" * 64, "bound": 0.1, "cap": 2, "windows_mean": 1e30},
            "'cells.windows_mean' is 1e+30",
        ),
        ("cells", {"model": "c.onnx", "sha256": "b" * 64, "bound": 0.1}, "'cells.cap' is missing"),
    ],
)
def test_a_bad_refine_record_is_one_line_naming_the_key(key, value, says) -> None:  # type: ignore[no-untyped-def]
    entry = dict(GOOD, **{key: value})
    with pytest.raises(EdgeqError) as e:
        refine_record({"refine": entry}, "x.int8.onnx", 16)
    assert says in str(e.value) and "\n" not in str(e.value) and "'x.int8.onnx'" in str(e.value)


def test_one_record_both_ways() -> None:
    """What calibrate writes is what every reader gets back, field for field, and the dict is
    plain JSON (None fields left out)."""
    rec = RefineRecord(
        float_model="m.onnx",
        float_sha256="a" * 64,
        default="cells",
        default_k=4,
        bound=0.25,
        max_rotations=5,
        coverage=0.995,
        bound_states=200,
        cells=CellsRecord("m.cells.onnx", "b" * 64, bound=0.03, cap=3, block=4, states=200, windows_mean=6.5),
    )
    d = rec.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["cells"] == {
        "model": "m.cells.onnx",
        "sha256": "b" * 64,
        "bound": 0.03,
        "cap": 3,
        "block": 4,
        "states": 200,
        "windows_mean": 6.5,
    }
    assert "gap_max" not in d and "cells_refused" not in d
    assert RefineRecord.from_dict(json.loads(json.dumps(d)), "x", 16) == rec


def test_a_good_record_gives_its_modes() -> None:
    e = refine_record(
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

    def mode(word: str):  # type: ignore[no-untyped-def]
        return resolve(parse_request(word, 16), e, FILE).mode

    assert mode("auto") == Mode("cells", bound=0.03, cap=3)
    assert mode("adaptive") == Mode("rotations", k=4, bound=0.1)
    assert mode("2") == Mode("rotations", k=2)
    assert (
        Mode("cells", bound=0.03, cap=3).label == "cells" and Mode("rotations", k=2).label == "rotations k=2"
    )
    old = refine_record({"refine": GOOD}, "x", 16)  # a file with the whole-rotation rule only
    assert old is not None and old.cells is None
    assert resolve(Request("auto"), old, FILE).mode == Mode("rotations", k=4, bound=0.1)
    with pytest.raises(EdgeqError, match="has no cells rule"):
        resolve(Request("cells"), old, FILE)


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
