"""Messages that say what happened: each value, file and setting that edgeq refuses is refused
for what it is, in one line, and what edgeq accepts elsewhere is accepted here too.

- a whole number is a Python int or a numpy integer, wherever edgeq takes one (one test:
  ``edgeq.runtime.bounds.integer``);
- a model path that is not a regular file is named as what it is (``edgeq.fileio.check_regular``);
- one bound per number (``stats_window``: Runtime, ClosedLoop, LoopStats and the docs);
- the interrupt line names as kept only files that are there (``edgeq.fileio.written``);
- a scratch folder asked for by name (``EDGEQ_SCRATCH``) is used or refused, never ignored;
- a bench entry's options are checked before work, ``threads`` as ``--threads`` is;
- a recipe takes what the command line takes (``calibrate.data: synth``) and refuses a key
  given twice;
- a model whose name is not UTF-8 is opened from its bytes, and calibrated under that name;
- a message is one line whatever name it quotes (``edgeq.errors.one_line``, in ``EdgeqError``);
- the measurement cache's note names a lock that cannot be taken, also on a busy machine.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edgeq import fileio
from edgeq.errors import EdgeqError
from edgeq.runtime import ClosedLoop, Runtime
from edgeq.runtime.bounds import MAX_STATS_WINDOW, integer, parse_count, whole
from edgeq.runtime.digest import graph_bytes

FIXTURES = Path(__file__).parent / "fixtures"


def _scene() -> Any:
    z = np.load(FIXTURES / "scenes.npz")
    return z["color"][0], z["depth"][0]


# -- whole numbers: a Python int or a numpy integer ------------------------------------------------
def test_numpy_integers_are_whole_numbers_wherever_an_int_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for v in (np.int64(2), np.int32(2), np.uint8(2), 2):
        assert integer(v) == 2 and type(integer(v)) is int
        assert type(whole("n", v, 1, 4)) is int and parse_count(v, "n", 1, 4) == 2
    for v in (True, 2.0, "2", np.float64(2), None):
        assert integer(v) is None
    # backend auto measures and records its choice (JSON): the thread count must be an int there
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    rt = Runtime(FIXTURES / "tiny-160.onnx", threads=np.int64(2), stats_window=np.int32(5))
    assert "2 threads" in rt.describe()
    for _ in range(7):
        rt.step(*_scene(), previous=None)
    assert len(rt.timings()) == 5  # the window of 5 steps
    rt.close()
    plain = Runtime(FIXTURES / "tiny-160.int8.onnx", backend="ort-int8", refine=np.int64(0))
    assert not plain.refine_mode.refines
    plain.close()
    with pytest.raises(EdgeqError, match="threads np.int64\\(0\\)|threads 0"):
        Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32", threads=np.int64(0))


# -- a model path that is not a regular file --------------------------------------------------------
def test_a_model_path_that_is_not_a_regular_file_is_named_as_what_it_is(tmp_path: Path) -> None:
    from edgeq.runtime.onnx_meta import read_spec

    os.mkfifo(tmp_path / "pipe.onnx")
    (tmp_path / "folder.onnx").mkdir()
    for name, words in (
        ("pipe.onnx", "is a FIFO (named pipe)"),
        ("folder.onnx", "is a folder"),
        ("no.onnx", "does not exist"),
    ):
        for open_it in (
            lambda p: Runtime(p),
            lambda p: Runtime(p, backend="ort-fp32"),
            lambda p: Runtime(p, backend="openvino"),
            read_spec,
        ):
            with pytest.raises(EdgeqError) as e:
                open_it(tmp_path / name)
            assert words in str(e.value) and name in str(e.value) and "\n" not in str(e.value)


# -- one bound per number ---------------------------------------------------------------------------
def test_stats_window_has_one_bound(tmp_path: Path) -> None:
    from edgeq.runtime.loop_stats import LoopStats

    assert MAX_STATS_WINDOW == 1_000_000
    assert "| 1 .. 1,000,000 |" in (Path(__file__).parents[1] / "docs" / "robustness.md").read_text()
    rt = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32", stats_window=MAX_STATS_WINDOW)
    for make in (
        lambda w: Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32", stats_window=w),
        lambda w: ClosedLoop(rt, stats_window=w),
        lambda w: LoopStats(w),
    ):
        with pytest.raises(
            EdgeqError, match="stats_window 5000000 is not accepted; expected a whole number 1 .. 1,000,000"
        ):
            make(5_000_000)
    rt.close()


# -- what an interrupt says it kept -----------------------------------------------------------------
def test_the_interrupt_line_names_only_files_that_are_there(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from edgeq.cli import guard

    scratch = fileio.run_scratch(tmp_path)
    inside = scratch / "work" / "a.int8.onnx"  # what a command writes in its scratch folder
    inside.parent.mkdir()
    fileio.atomic_write_text(inside, "x")
    kept = tmp_path / "report.json"
    fileio.atomic_write_text(kept, "{}")
    assert inside in fileio.written()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        guard.interrupted(KeyboardInterrupt())  # removes the scratch folder, then says what was kept
    line = capsys.readouterr().err.strip()
    assert e.value.code == 130 and "\n" not in line
    assert not scratch.exists() and inside not in fileio.written() and kept in fileio.written()
    assert str(scratch) not in line and "a.int8.onnx" not in line, line


# -- a scratch folder asked for by name -------------------------------------------------------------
def test_edgeq_scratch_that_is_not_a_folder_is_refused(
    run_cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    plain = tmp_path / "plain"
    plain.write_text("x")
    for target, words in (
        (plain, "is a regular file, not a folder"),
        (Path(os.devnull), "is a character device"),
    ):
        monkeypatch.setenv(fileio.SCRATCH_ENV, str(target))
        code, out, err = run_cli(["models"])
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
        assert words in lines[0] and fileio.SCRATCH_ENV in lines[0] and "Traceback" not in err
    assert plain.read_text() == "x"


# -- a bench entry's options ------------------------------------------------------------------------
def test_bench_entry_options_are_checked_before_work(run_cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.bench.options import entry_options

    assert entry_options("ort-int8", "threads=2:spin=1") == {"threads": 2, "spin": "1"}
    model = shutil.copy(FIXTURES / "tiny-160.int8.onnx", tmp_path / "m.int8.onnx")
    for entry, words in (
        ("ort-int8:threads=0", "ort-int8:threads '0' is not accepted; expected a whole number 1 .. 256"),
        ("ort-int8:threads=300", "1 .. 256"),
        ("ort-int8:thread=2", "backend option 'thread' of entry 'ort-int8' is not accepted"),
        ("ort-int8:refine=99", "refine"),
        ("ort-int8:spin", "expected KEY=VALUE"),
    ):
        before = sorted(os.listdir(tmp_path))
        code, out, err = run_cli(["bench", model, "--backend", entry, "--steps", "1"])
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
        assert words in lines[0] and "Traceback" not in err
        assert sorted(os.listdir(tmp_path)) == before  # refused before any model was made


# -- recipes take what the command line takes ------------------------------------------------------
def test_recipes_take_the_data_words_and_refuse_a_key_given_twice(tmp_path: Path) -> None:
    from edgeq.recipe import load_recipe

    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    for word in ("synth", "sim"):
        (tmp_path / "r.yaml").write_text(f"model: m.onnx\ncalibrate: {{data: {word}, images: 6}}\n")
        assert load_recipe(tmp_path / "r.yaml").stages["calibrate"]["data"] == word
    (tmp_path / "r.yaml").write_text("model: m.onnx\ncalibrate: {data: nowhere}\n")
    with pytest.raises(EdgeqError, match="'calibrate.data' names .*nowhere', which does not exist"):
        load_recipe(tmp_path / "r.yaml")
    for body, key, lines in (
        ("model: m.onnx\ncalibrate:\n  images: 6\n  images: 60\n", "images", "3 and 4"),
        ("model: m.onnx\nmodel: other.onnx\ncalibrate: {}\n", "model", "1 and 2"),
        ("model: m.onnx\nbench: {backend: ort-fp32, steps: 2, steps: 3}\n", "steps", "2 and 2"),
    ):
        (tmp_path / "r.yaml").write_text(body)
        with pytest.raises(EdgeqError) as e:
            load_recipe(tmp_path / "r.yaml")
        msg = str(e.value)
        assert f"key '{key}' is given twice in one mapping (lines {lines})" in msg and "\n" not in msg


# -- a model whose name is not UTF-8 ----------------------------------------------------------------
def test_a_model_whose_name_is_not_utf8_is_opened_from_its_bytes(tmp_path: Path) -> None:
    """Linux names are bytes: ``\\xff.onnx`` holds the same bytes as the fixture and must give the
    same Q maps on each backend (the same bytes, the same library: bit for bit)."""
    onnx = pytest.importorskip("onnx")
    bad = os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xff-m.onnx")
    shutil.copy(FIXTURES / "tiny-160.onnx", bad)
    color, depth = _scene()
    for backend in ("ort-fp32", "openvino"):
        ref = Runtime(FIXTURES / "tiny-160.onnx", backend=backend)
        got = Runtime(bad, backend=backend)
        ref.step(color, depth, previous=None)
        got.step(color, depth, previous=None)
        np.testing.assert_array_equal(got.last_coarse, ref.last_coarse)
        ref.close()
        got.close()
    # weights in an external data file are found only from a path: said in one line
    ext = os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xfe-e.onnx")
    onnx.save_model(
        onnx.load(str(FIXTURES / "tiny-160.onnx")),
        ext,
        save_as_external_data=True,
        location="e.data",
        size_threshold=0,
    )
    with pytest.raises(EdgeqError, match="not valid UTF-8 and its weights lie in external data") as e:
        Runtime(ext, backend="ort-fp32")
    assert "\n" not in str(e.value)


def test_a_model_whose_name_is_not_utf8_is_calibrated_under_that_name(run_cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The INT8 file is checked by ONNX Runtime before its rename, at its temporary path: that
    path is UTF-8 whatever the output's name (``edgeq.fileio.temp_name``); what the command
    prints names it as an error line would (``edgeq.errors.NAME_ERRORS``). The graph made is
    the one made under plain names (the same bytes in, the same seed), and the file set (the
    INT8 file, its twin copied under the fp32 file's name) opens and decides."""
    src = os.fsdecode(os.fsencode(str(tmp_path)) + b"/\xff-m.onnx")
    shutil.copy(FIXTURES / "tiny-160.onnx", src)
    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "plain.onnx")
    out = os.fsdecode(os.fsencode(str(tmp_path)) + b"/q/\xfe.int8.onnx")
    args = ["--images", "6", "--heldout", "0", "--data", "synth", "--no-progress"]
    code, printed, err = run_cli(["calibrate", src, "-o", out] + args)
    assert code == 0, err
    # a strict stdout (a UTF-8 locale's, as capsys's) prints the name's bytes as an error line does
    assert "wrote " in printed and "\\xfe.int8.onnx" in printed and "\\xff-m.onnx" in printed
    # a real process on a UTF-8 locale (stdout strict, stderr backslashreplace): both name it so
    import subprocess
    import sys

    env = dict(os.environ, PYTHONIOENCODING="utf-8:strict")
    run = subprocess.run(
        [sys.executable, "-m", "edgeq", "bench", src, "--backend", "ort-fp32", "--steps", "1"],
        env=env,
        capture_output=True,
        timeout=300,
    )
    text = (run.stdout + run.stderr).decode("utf-8")  # valid UTF-8: no raw byte of the name
    assert run.returncode == 0 and "Traceback" not in text, text[-2000:]
    assert "\\xff-m.onnx" in run.stderr.decode() and "\\udc" not in text
    code, _, err = run_cli(
        ["calibrate", tmp_path / "plain.onnx", "-o", tmp_path / "r" / "p.int8.onnx"] + args
    )
    assert code == 0, err
    assert os.path.isfile(os.path.join(os.path.dirname(out), os.path.basename(src)))  # the twin's copy
    assert not [n for n in os.listdir(os.path.dirname(out)) if n.endswith(fileio.TMP_MARK)]
    # the same calibration as under plain names: the same graph, bit for bit
    plain = tmp_path / "r" / "p.int8.onnx"
    assert (
        hashlib.sha256(graph_bytes(Path(out).read_bytes())).digest()
        == hashlib.sha256(graph_bytes(plain.read_bytes())).digest()
    )
    color, depth = _scene()
    rt = Runtime(out, backend="ort-int8", refine="twin")  # its twin opened by its own name
    assert rt.refine_mode.label == "fp32 twin"
    rt.step(color, depth, previous=None)
    rt.close()


# -- one line, whatever a message quotes -----------------------------------------------------------
def test_a_message_is_one_line_whatever_name_it_quotes(run_cli, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A file name may hold a newline, a carriage return, an escape code or bytes that are not
    UTF-8 (Linux allows all but ``/`` and NUL): each message quoting one is still one line, the
    character written as its Python escape (hand-written references below)."""
    from edgeq.errors import one_line
    from edgeq.runtime.digest import GRAPH_DIGEST_KEY

    assert one_line("a\nb\rc\td\x1b[0m") == "a\\nb\\rc\\td\\x1b[0m"
    assert (
        one_line(os.fsdecode(b"\xff.onnx")) == "\\xff.onnx"
        and one_line("caf\u00e9 \u00fc") == "caf\u00e9 \u00fc"
    )
    assert str(EdgeqError("model 'x\ny.onnx' is bad")) == "model 'x\\ny.onnx' is bad"
    # a file whose stored digest does not match, under a name with a newline: the library's line
    data = (FIXTURES / "tiny-160.onnx").read_bytes()
    at = data.index(GRAPH_DIGEST_KEY.encode()) + len(GRAPH_DIGEST_KEY) + 2  # the digest's first hex digit
    flipped = data[:at] + (b"0" if data[at : at + 1] != b"0" else b"1") + data[at + 1 :]
    for name, shown in (("x\ny.onnx", "x\\ny.onnx"), ("x\ry\x1b.onnx", "x\\ry\\x1b.onnx")):
        (tmp_path / name).write_bytes(flipped)
        with pytest.raises(EdgeqError, match="is corrupted") as e:
            Runtime(tmp_path / name, backend="ort-fp32")
        assert "\n" not in str(e.value) and "\r" not in str(e.value) and shown in str(e.value)
        # the command line's: a missing model, a corrupted one
        for args in (
            ["bench", tmp_path / ("no-" + name), "--backend", "ort-fp32", "--steps", "1"],
            ["bench", tmp_path / name, "--backend", "ort-fp32", "--steps", "1"],
        ):
            code, out, err = run_cli(args)
            lines = err.strip().splitlines()
            assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
            assert shown in lines[0] and "\r" not in err


# -- the measurement cache's note -------------------------------------------------------------------
@pytest.mark.parametrize("where", ["file", "devnull", "lock-folder"])
def test_a_cache_that_cannot_be_locked_is_named_on_a_busy_machine_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    """The lock is why nothing can be cached, whatever the load: the note names it first, then
    the load it measured under (a note saying only "load 7.9" would promise a cache next time)."""
    from edgeq.runtime.backends import measured

    if where == "file":
        (tmp_path / "plain").write_text("x")
        monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "plain"))
        want = "is a regular file, not a folder"
    elif where == "devnull":
        monkeypatch.setenv("EDGEQ_CACHE", os.devnull)
        want = "'/dev/null' is a character device, not a folder"
    else:
        monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
        (tmp_path / "cache" / "autotune" / measured.LOCK_NAME).mkdir(parents=True)
        want = "it is a folder, not a lock file"
    monkeypatch.setattr(measured, "load_now", lambda: (40.0, 40.0, 40.0))  # far above BUSY_LOAD a core
    monkeypatch.delenv(measured.MODE_ENV, raising=False)
    t1, t4 = measured.Timings(1.0, 0.9, 1.1, 5), measured.Timings(4.0, 3.9, 4.1, 5)
    got = measured.measured_choice({"candidates": ["a", "b"]}, lambda: ({"a": t1, "b": t4}, {}, []))
    assert got.record is not None and got.record.choice == "a" and not got.cached
    note = got.not_cached
    assert note.startswith("cannot lock ") and want in note and "\n" not in note, note
    assert "load 40.00 on" in note and note.index(want) < note.index("load 40.00")


def test_a_bad_path_choice_entry_is_said_and_measured_again(
    run_cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    """The exact path an INT8 file takes (refined INT8 or its fp32 twin) is measured through the
    one measurement helper: a cache entry edited after it was written is named in the path note,
    and the paths are measured again (never read as if it were good, never dropped silently)."""
    from edgeq.runtime.backends import measured

    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    args = ["--images", "6", "--heldout", "6", "--data", "synth", "--no-progress"]
    code, _, err = run_cli(["calibrate", tmp_path / "m.onnx", "-o", tmp_path / "q" / "m.int8.onnx"] + args)
    assert code == 0, err
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(measured.MODE_ENV, raising=False)
    monkeypatch.setattr(measured, "why_not_cached", lambda *a: None)  # keep every measurement
    with Runtime(tmp_path / "q" / "m.int8.onnx") as rt:
        assert rt.path_note and "measured now" in rt.path_note, rt.path_note
    entries = sorted((tmp_path / "cache" / "autotune").glob("*.json"))
    assert entries
    for f in entries:
        f.write_text(f.read_text().replace('"median_ms"', '"median_msX"', 1))
    with Runtime(tmp_path / "q" / "m.int8.onnx") as rt:
        note = rt.path_note
    assert "measured now" in note and "ignored the cached entry: cache entry '" in note, note
    assert "'measured.refined.median_ms' is missing" in note or "'measured.twin.median_ms' is missing" in note
