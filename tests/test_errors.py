"""The one "first line of a library error" helper: what EdgeqError quotes of a foreign message."""

from __future__ import annotations

from edgeq.errors import first_line


def test_first_non_empty_line_cut_to_the_limit() -> None:
    e = RuntimeError("\n  [ONNXRuntimeError] : 10 : INVALID_GRAPH : bad node  \nframe 1\nframe 2")
    assert first_line(e) == "[ONNXRuntimeError] : 10 : INVALID_GRAPH : bad node"
    assert first_line(e, limit=18) == "[ONNXRuntimeError]"
    assert first_line(e, lines=2) == "[ONNXRuntimeError] : 10 : INVALID_GRAPH : bad node frame 1"


def test_empty_message_gives_the_type_not_an_index_error() -> None:
    assert first_line(EOFError()) == "EOFError"
    assert first_line(ValueError("   \n\n")) == "ValueError"
    assert first_line("") == "no details"
    assert first_line("parser: line 3\nmore") == "parser: line 3"
