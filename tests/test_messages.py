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
- a model whose name is not UTF-8 is opened from its bytes.
"""

from __future__ import annotations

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
