"""The output guard knows every file a command writes, siblings included: an INT8 file's twin copy
and cells graph, the ranges a dying calibration keeps, a QAT file's curve and summary; each is
checked against every input and every other output before any work (nothing is written)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from edgeq.errors import EdgeqError
from edgeq.outputs import check_outputs

FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture
def src(tmp_path: Path) -> Path:
    (tmp_path / "src").mkdir()
    (tmp_path / "out").mkdir()
    model = tmp_path / "src" / "a.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    return model


def _files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.parametrize(
    "output, sibling",
    [
        (
            "out/a.onnx",
            "float twin (copied beside -o under the fp32 file's name)",
        ),  # the twin goes to out/a.onnx: the INT8 file's name
        (
            "src/a.cells.onnx",
            "cells graph (written beside -o as a.cells.onnx)",
        ),  # beside the model: the cells graph's name
        ("out/a.cells.onnx", "cells graph (written beside -o as a.cells.onnx)"),
    ],
)
def test_calibrate_refuses_an_output_that_is_one_of_its_siblings(
    src: Path, run_cli, output: str, sibling: str
) -> None:
    before = {d: _files(src.parents[1] / d) for d in ("src", "out")}
    out = src.parents[1] / output
    code, _, err = run_cli(
        ["calibrate", src, "-o", out, "--data", "synth", "--images", "2", "--heldout", "2"]
    )
    assert code == 2 and sibling in err and "same file" in err and str(out) in err, err
    assert len(err.strip().splitlines()) == 1
    assert {d: _files(src.parents[1] / d) for d in ("src", "out")} == before  # nothing written


def test_calibrate_with_no_twin_has_no_twin_siblings(src: Path) -> None:
    from edgeq.quant.run import calibrate_outputs

    out = src.parents[1] / "out" / "a.onnx"
    check_outputs([src], calibrate_outputs(src, out, "0"))  # refine 0: no twin copy, no cells graph
    with pytest.raises(EdgeqError, match="same file"):
        check_outputs([src], calibrate_outputs(src, out, "auto"))


def test_an_input_or_output_named_as_the_kept_ranges_is_refused(src: Path, run_cli) -> None:
    out = src.parents[1] / "out" / "q.onnx"
    taken = out.with_name("q.calib-0123456789abcdef.ranges.json")  # forget_ranges would remove it
    code, _, err = run_cli(["calibrate", src, "-o", out, "--json", taken, "--data", "synth"])
    assert code == 2 and "ranges kept beside -o" in err and str(taken) in err, err
    other = out.with_name("q.calib-0123456789abcdef.json")  # not the ranges' name: accepted by the guard
    from edgeq.quant.run import calibrate_outputs

    check_outputs([src], {**calibrate_outputs(src, out), "--json": (other, ".json")})
    taken.write_text("{}")  # an input of that name (a read file) is refused as well
    with pytest.raises(EdgeqError, match="would write over or remove the input"):
        check_outputs([src, taken], calibrate_outputs(src, out))


def test_a_recipe_calibrate_output_over_its_twin_copy_is_refused(src: Path) -> None:
    from edgeq.recipe import load_recipe

    root = src.parents[1]
    recipe = root / "r.yaml"
    recipe.write_text("model: src/a.onnx\ncalibrate: {output: out/a.onnx, images: 2}\n")
    with pytest.raises(EdgeqError) as e:
        load_recipe(recipe)
    assert (
        "the float twin (copied beside" in str(e.value)
        and "same file" in str(e.value)
        and "\n" not in str(e.value)
    )
    recipe.write_text("model: src/a.onnx\ncalibrate: {output: out/a.onnx, images: 2, refine: 0}\n")
    assert load_recipe(recipe).stages["calibrate"]["output"] == root / "out" / "a.onnx"
    (root / "other").mkdir()  # another model of the same name: its twin copy would replace src/a.onnx
    shutil.copy(src, root / "other" / "a.onnx")
    recipe.write_text("model: src/a.onnx\ncalibrate: {model: other/a.onnx, output: src/q.onnx}\n")
    with pytest.raises(EdgeqError) as e:
        load_recipe(recipe)
    assert "the float twin (copied beside" in str(e.value) and "would write over" in str(e.value)
    assert str(src) in str(e.value)


def test_qat_json_over_its_own_summary_is_refused(tmp_path: Path, run_cli) -> None:
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"not read: the guard runs first")
    out = tmp_path / "q.onnx"
    code, _, err = run_cli(["qat", ckpt, "-o", out, "--json", tmp_path / "q.qat.json"])
    assert code == 2 and "QAT summary of -o" in err and "same file" in err, err
    code, _, err = run_cli(["qat", ckpt, "-o", out, "--json", tmp_path / "q.qat.png.json"])
    assert "same file" not in err


def test_build_engine_declares_sidecars_and_the_refine_engines(tmp_path: Path, run_cli) -> None:
    from trt.cells_files import deploy

    model = tmp_path / "m.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", model)
    out = tmp_path / "x.engine"
    code, _, err = run_cli(["build-engine", model, "-o", out, "--json", tmp_path / "x.engine.json"])
    assert code == 2 and "the sidecar of -o" in err and "same file" in err, err
    code, _, err = run_cli(["build-engine", model, "--json", tmp_path / "m.trt-fp16.engine.json"])
    assert code == 2 and "the sidecar of -o" in err, err  # the default engine's sidecar
    code, _, err = run_cli(
        ["build-engine", model, "--precision", "int8", "-o", out, "--json", tmp_path / "x.calib.json"]
    )
    assert code == 2 and "the calibration facts of -o" in err, err
    files = deploy(tmp_path / "d")  # an INT8 file with its twin m.onnx and cells graph beside it
    twin_engine = files["twin"].with_name("m.trt-fp16.engine")
    before = _files(tmp_path / "d")
    code, _, err = run_cli(
        ["build-engine", files["int8"], "--precision", "int8", "--refine", "2", "-o", twin_engine]
    )
    assert code == 2 and "the twin's engine" in err and "same file" in err, err
    assert _files(tmp_path / "d") == before
