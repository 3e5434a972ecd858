"""Every file edgeq reads is untrusted. The one reader (regular files only, without
blocking, a size bound), the record schemas (types, ranges), the one text-number parser, and the
names libraries cannot take. References: os.stat's file types, Python's own int / float rules,
and hand-written expectations; no file is changed by a refusal."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any, Callable, Dict

import pytest

from edgeq import fileio
from edgeq.errors import EdgeqError
from edgeq.runtime import records as R
from edgeq.runtime.bounds import QUOTE_CHARS, parse_count, quote, read_json_file

FIXTURES = Path(__file__).parent / "fixtures"


def _in_time(fn: Callable[[], Any], seconds: float = 60.0) -> Any:
    """Run ``fn`` in a thread; a hang (a FIFO opened for reading blocks until a writer comes) fails
    the test instead of blocking the suite. Not a timing test: the bound is far above the run."""
    out: Dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), "hung"
    if "error" in out:
        raise out["error"]
    return out.get("value")


# -- the one reader ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["fifo", "folder", "char-device", "socket", "nul", "missing"])
def test_only_regular_files_are_read_and_a_fifo_never_blocks(tmp_path: Path, kind: str) -> None:
    p = tmp_path / "x.json"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "folder":
        p.mkdir()
    elif kind == "char-device":
        p = Path("/dev/null")
    elif kind == "socket":
        import socket

        s = socket.socket(socket.AF_UNIX)
        s.bind(str(p))
    elif kind == "nul":
        p = tmp_path / "x\x00.json"
    words = {
        "fifo": "is a FIFO (named pipe); expected a regular file",
        "folder": "is a folder",
        "char-device": "is a character device",
        "socket": "is a socket",
        "nul": "NUL byte",
        "missing": "cannot read",
    }[kind]
    for read in (
        lambda: fileio.read_regular(p),
        lambda: read_json_file(p),
        lambda: fileio.file_sha256(p),
        lambda: R.read_record(p, R.json_value()),
    ):
        with pytest.raises(EdgeqError, match=words.replace("(", r"\(").replace(")", r"\)")) as e:
            _in_time(read)
        assert "\n" not in str(e.value)


def test_size_bound_before_reading(tmp_path: Path) -> None:
    p = tmp_path / "big.json"
    with open(p, "wb") as f:
        f.truncate(4 << 30)  # a 4 GB sparse file: refused from its size, nothing read
    with pytest.raises(EdgeqError, match="is 4,294,967,296 bytes; accepted: at most 1,048,576"):
        fileio.read_regular(p)
    with pytest.raises(EdgeqError, match="accepted: at most 1,024"):
        fileio.file_sha256(p, max_bytes=1024)
    (tmp_path / "ok.json").write_text('{"a": 1}')
    assert fileio.read_regular(tmp_path / "ok.json", max_bytes=8) == b'{"a": 1}'
    with pytest.raises(EdgeqError, match="at most 7"):
        fileio.read_regular(tmp_path / "ok.json", max_bytes=7)


@pytest.mark.parametrize(
    "text, words",
    [
        ("[" * 30_000 + "]" * 30_000, "nests JSON deeper than 32 levels"),
        ('{"a": ' + "9" * 5000 + "}", "holds a number of 5,000 digits"),
        ("\xff", "not UTF-8"),
        ("{", "not valid JSON"),
    ],
)
def test_json_limits_are_one_line(tmp_path: Path, text: str, words: str) -> None:
    p = tmp_path / "r.json"
    p.write_bytes(text.encode("latin-1") if text == "\xff" else text.encode())
    with pytest.raises(EdgeqError, match=words) as e:
        R.read_record(p, R.json_value())
    assert "\n" not in str(e.value) and len(str(e.value)) < 300


# -- schemas ------------------------------------------------------------------------------------
REC = R.obj(
    {
        "n": R.integer(0, 100),
        "ms": R.number(1e-3, 1e6),
        "name": R.text(16, ("a", "b")),
        "flag": R.boolean(),
        "xs": R.array(R.number(0, 1), 3),
        "opt": R.nullable(R.integer(0, 9)),
        "by": R.mapping(R.obj({"v": R.integer(0, 5)}), 2),
    },
    optional=("opt", "by"),
)
GOOD = {"n": 5, "ms": 2, "name": "a", "flag": False, "xs": [0.5], "by": {"k": {"v": 1}}}


@pytest.mark.parametrize(
    "change, words",
    [
        ({"n": True}, "'n' is True; expected a whole number 0 .. 100"),  # bool is not int
        ({"n": 2.0}, "'n' is 2.0"),
        ({"n": 10**400}, "'n' is 1000000000"),
        ({"n": -1}, "'n' is -1"),
        ({"ms": 1e-300}, "'ms' is 1e-300; expected a finite number >= 0.001"),
        ({"ms": 10**400}, "'ms' is 1000000000"),
        ({"ms": float("nan")}, "'ms' is nan"),
        ({"ms": float("inf")}, "'ms' is inf"),
        ({"ms": "1"}, "'ms' is '1'"),
        ({"name": []}, "'name' is []; expected one of a, b"),
        ({"name": "c"}, "'name' is 'c'"),
        ({"flag": 0}, "'flag' is 0; expected true or false"),
        ({"xs": "abc"}, "'xs' is 'abc'"),
        ({"xs": [0.5, 2]}, "'xs[1]' is 2"),
        ({"xs": [0] * 4}, "'xs' is [0, 0, 0, 0]; expected an array of 0 .. 3"),
        ({"opt": "x"}, "'opt' is 'x'; expected null or"),
        ({"by": {"k": {"v": 9}}}, "'by.k.v' is 9"),
        ({"by": {"a": {"v": 1}, "b": {"v": 1}, "c": {"v": 1}}}, "'by' is"),
        ({"n": None}, "'n' is null"),
    ],
)
def test_schema_types_and_ranges_name_the_key(change: Dict[str, Any], words: str) -> None:
    with pytest.raises(EdgeqError) as e:
        R.check_record({**GOOD, **change}, REC, "rec.json")
    assert str(e.value).startswith("rec.json: ") and words in str(e.value), str(e.value)
    assert "\n" not in str(e.value) and len(str(e.value)) < 300


def test_schema_accepts_the_good_record_and_names_a_missing_key() -> None:
    assert R.check_record(GOOD, REC, "r")["ms"] == 2.0 and isinstance(
        R.check_record(GOOD, REC, "r")["ms"], float
    )
    bad = dict(GOOD)
    del bad["flag"]
    with pytest.raises(EdgeqError, match="'flag' is missing; expected true or false"):
        R.check_record(bad, REC, "r")
    strict = R.obj({"a": R.integer(0, 1)}, extra=False)
    with pytest.raises(EdgeqError, match="'zz' is not a field"):
        R.check_record({"a": 0, "zz": 1}, strict, "r")
    with pytest.raises(EdgeqError, match="at most 3 entries"):
        R.check_record([[1, 2], [3]], R.json_value(3), "r")


def test_a_huge_value_is_quoted_within_the_limit() -> None:
    with pytest.raises(EdgeqError) as e:
        R.check_record({**GOOD, "name": "x" * 500_000}, REC, "r")
    assert len(str(e.value)) < 250 and "(500,000 characters)" in str(e.value)
    assert len(quote("y" * 10**6)) <= QUOTE_CHARS + 30 and len(quote(list(range(10**5)))) <= QUOTE_CHARS + 30


# -- numbers given as text --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text", ["²", "١٢", "３", "9" * 5000, "-1", "+1", "1_0", "1.0", "0x10", "", " ", "1e3", "17", "4\x00"]
)
def test_parse_count_takes_ascii_digits_within_the_bound_only(text: str) -> None:
    assert "²".isdigit() and "١٢".isdigit()  # the trap: str.isdigit accepts these
    with pytest.raises(EdgeqError) as e:
        parse_count(text, "--refine", 0, 16)
    msg = str(e.value)
    assert msg.startswith("--refine ") and "expected a whole number 0 .. 16 in ASCII digits" in msg
    assert "\n" not in msg and len(msg) < 200


def test_parse_count_accepts_what_int_would_within_range() -> None:
    for text, value in (("0", 0), ("16", 16), (" 4 ", 4), ("004", 4), (7, 7)):
        assert parse_count(text, "--refine", 0, 16) == value
    with pytest.raises(EdgeqError):
        parse_count(True, "--refine", 0, 16)


# -- names a library cannot take ---------------------------------------------------------------------
def test_recipe_paths_with_a_nul_byte_or_bad_bytes(tmp_path: Path) -> None:
    from edgeq.recipe import load_recipe

    for model, words in (
        ("m\x00.onnx", "holds a NUL byte"),
        (os.fsdecode(b"\xff.onnx"), "not a UTF-8 file name"),
    ):
        p = tmp_path / "r.yaml"
        p.write_text(
            json.dumps({"model": model, "bench": {"backend": "ort-fp32"}}),
            encoding="utf-8",
            errors="surrogateescape",
        )
        before = sorted(os.listdir(tmp_path))
        with pytest.raises(EdgeqError, match=words) as e:
            load_recipe(p)
        assert "\n" not in str(e.value) and sorted(os.listdir(tmp_path)) == before


def test_guard_is_the_one_output_check(tmp_path: Path) -> None:
    """edgeq.cli.guard.guard and the recipes' check_outputs are one function: a hard link and a
    named input are refused by both with the same words."""
    from edgeq.cli.guard import guard
    from edgeq.outputs import check_outputs

    src = tmp_path / "in.json"
    src.write_text("{}")
    os.link(src, tmp_path / "link.json")
    for check in (
        lambda: guard(inputs=[src], outputs={"--json": (tmp_path / "link.json", ".json")}),
        lambda: check_outputs([src], {"--json": (tmp_path / "link.json", ".json")}),
    ):
        with pytest.raises(EdgeqError, match="is the input"):
            check()
    with pytest.raises(EdgeqError, match="would write over .*the study's record"):
        guard(inputs=[("the study's record", src)], outputs={"--json": (src, ".json")})


# -- a command's inputs -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["fifo", "char-device", "socket"])
def test_a_command_input_that_is_a_special_file_is_named_as_what_it_is(
    tmp_path: Path, run_cli, kind: str
) -> None:  # type: ignore[no-untyped-def]
    """Each command's inputs, checked by the guard before any work: a model, a checkpoint, a
    ``--data`` source that is a FIFO, a device or a socket is named as what it is, in one line,
    exit 2, and never opened (a FIFO would wait for a writer)."""
    import shutil

    special = tmp_path / "special.onnx"
    if kind == "fifo":
        os.mkfifo(special)
    elif kind == "char-device":
        special = Path(os.devnull)
    else:
        import socket

        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(special))
    words = {
        "fifo": "is a FIFO (named pipe); expected a regular file",
        "char-device": "is a character device; expected a regular file",
        "socket": "is a socket; expected a regular file",
    }[kind]
    model = shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    for args in (
        ["bench", special, "--backend", "ort-fp32", "--steps", "1"],
        ["compare", model, special, "--images", "2", "--data", "synth"],
        ["calibrate", model, "--images", "6", "--data", special, "-o", tmp_path / "q.int8.onnx"],
        ["export", special, "-o", tmp_path / "e.onnx"],
    ):
        before = sorted(os.listdir(tmp_path))
        code, out, err = _in_time(lambda a=args: run_cli(a))
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (args[0], err)
        assert words in lines[0] and fileio.shown(special) in lines[0], (args[0], lines[0])
        assert sorted(os.listdir(tmp_path)) == before
