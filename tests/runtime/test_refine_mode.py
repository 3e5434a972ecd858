"""The one function that decides which refine mode runs (``resolve``), as a table: each row a
request, a file (precision and refine record), the float side's capabilities and the machine's
measured choice, and the mode and reason a person reading the rules by hand expects."""

from __future__ import annotations

from typing import Any, Optional

import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.refine import (
    PLAIN,
    TWIN,
    Capabilities,
    CellsRecord,
    Mode,
    ModelFile,
    RefineRecord,
    parse_request,
    resolve,
)

SHA = "a" * 64
CELLS = CellsRecord(model="m.cells.onnx", sha256="b" * 64, bound=0.03, cap=3, states=200)
#: a file with both rules (calibrate's default): cells, and whole rotations within 0.1 (at most 5)
BOTH = RefineRecord("m.onnx", SHA, default="cells", bound=0.1, max_rotations=5, bound_states=200, cells=CELLS)
#: a file without a cells rule (a network whose receptive field is not local)
ROTATIONS = RefineRecord("m.onnx", SHA, default="adaptive", bound=0.1, max_rotations=5, bound_states=200)
#: a file calibrated with --refine 3 (no held-out states: no bound)
FIXED = RefineRecord("m.onnx", SHA, default="fixed", default_k=3)
INT8 = ModelFile("m.int8.onnx", 16, "int8-qdq")
FP32 = ModelFile("m.onnx", 16, "fp32")
TRT_NO_ENGINE = Capabilities(
    tensorrt=True, cells_engine=False, engine_hint="no TensorRT engine of the cells graph"
)
TRT_ENGINE = Capabilities(tensorrt=True, cells_engine=True)
CELLS_MODE = Mode("cells", bound=0.03, cap=3)
ADAPTIVE = Mode("rotations", k=5, bound=0.1)

ROWS = [
    # request, record, file, capabilities, measured -> mode, words of the reason, caveat
    ("auto", BOTH, INT8, Capabilities(), None, CELLS_MODE, "the file's rule fitted on 200", False),
    ("auto", ROTATIONS, INT8, Capabilities(), None, ADAPTIVE, "the file's rule fitted on 200", False),
    ("auto", FIXED, INT8, Capabilities(), None, Mode("rotations", k=3), "the file's rule", False),
    ("cells", BOTH, INT8, Capabilities(), None, CELLS_MODE, "refine=cells, as asked", False),
    ("adaptive", BOTH, INT8, Capabilities(), None, ADAPTIVE, "refine=adaptive, as asked", False),
    ("2", BOTH, INT8, Capabilities(), None, Mode("rotations", k=2), "refine=2, as asked", False),
    ("twin", BOTH, INT8, Capabilities(), None, TWIN, "the fp32 twin decides alone", False),
    ("off", BOTH, INT8, Capabilities(), None, PLAIN, "plain INT8, as asked", False),
    ("auto", None, INT8, Capabilities(), None, PLAIN, "names no float twin", True),
    ("auto", None, FP32, Capabilities(), None, PLAIN, "", False),
    ("off", None, FP32, Capabilities(), None, PLAIN, "", False),
    # the backend's say: TensorRT without the cells graph's engine
    ("auto", BOTH, INT8, TRT_NO_ENGINE, None, ADAPTIVE, "whole rotations on the twin's engine", True),
    ("cells", BOTH, INT8, TRT_NO_ENGINE, None, CELLS_MODE, "the cells run on the CPU", True),
    ("auto", BOTH, INT8, TRT_ENGINE, None, CELLS_MODE, "the file's rule", False),
    # the machine's measured choice: only auto follows it
    ("auto", BOTH, INT8, Capabilities(), "twin", TWIN, "measured on this machine", False),
    ("auto", BOTH, INT8, Capabilities(), "refined", CELLS_MODE, "the file's rule", False),
    ("cells", BOTH, INT8, Capabilities(), "twin", CELLS_MODE, "as asked", False),
    ("auto", BOTH, INT8, TRT_NO_ENGINE, "twin", TWIN, "measured on this machine", False),
]


@pytest.mark.parametrize("word, record, file, caps, measured, mode, says, caveat", ROWS)
def test_resolve_table(  # type: ignore[no-untyped-def]
    word: str, record: Any, file: ModelFile, caps: Capabilities, measured: Optional[str], mode, says, caveat
) -> None:
    res = resolve(parse_request(word), record, file, caps, measured)
    assert res.mode == mode
    assert says in res.reason and "\n" not in res.reason
    assert res.caveat is caveat


@pytest.mark.parametrize(
    "word, record, file, says",
    [
        ("cells", ROTATIONS, INT8, "has no cells rule"),
        ("adaptive", FIXED, INT8, "has no measured rotation bound"),
        ("cells", None, INT8, "names no float twin"),
        ("twin", None, FP32, "is fp32"),
        ("17", BOTH, INT8, "0 .. 16"),
    ],
)
def test_a_request_the_file_cannot_serve_is_one_line(
    word: str, record: Any, file: ModelFile, says: str
) -> None:
    with pytest.raises(EdgeqError) as e:
        resolve(parse_request(word), record, file)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_k_is_capped_by_the_models_rotations() -> None:
    """A file with 4 rotations: the cells cap and the adaptive cap are at most 4."""
    small = ModelFile("s.int8.onnx", 4, "int8-qdq")
    wide = RefineRecord(
        "m.onnx", SHA, default="cells", bound=0.1, max_rotations=4, cells=CellsRecord("c.onnx", SHA, 0.03, 9)
    )
    assert resolve(parse_request("auto"), wide, small).mode == Mode("cells", bound=0.03, cap=4)
    assert resolve(parse_request("adaptive"), wide, small).mode == Mode("rotations", k=4, bound=0.1)
