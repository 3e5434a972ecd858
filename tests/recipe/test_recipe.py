"""`edgeq run RECIPE`: the schema's one-line errors (fast), and one small pipeline end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from edgeq.errors import EdgeqError
from edgeq.recipe import load_recipe

ROOT = Path(__file__).resolve().parents[2]


def _write(folder: Path, body: str) -> Path:
    path = folder / "r.yaml"
    path.write_text(body, encoding="utf-8")
    return path


@pytest.fixture
def model_file(tmp_path: Path) -> Path:
    p = tmp_path / "m.onnx"
    p.write_bytes(b"not read by the schema check")
    return p


@pytest.mark.parametrize(
    "body, message",
    [
        (
            "model: m.onnx\nbench: {backend: ort-fp32, stepz: 3}\n",
            "unknown key 'bench.stepz'; did you mean 'bench.steps'? valid: model, backend, arch",
        ),
        ("model: m.onnx\nbenchh: {backend: ort-fp32}\n", "unknown key 'benchh'; did you mean 'bench'?"),
        (
            "model: m.onnx\ncalibrate: {images: many}\n",
            "'calibrate.images' is 'many' (str); expected an integer",
        ),
        (
            "model: m.onnx\ncalibrate: {images: true}\n",
            "'calibrate.images' is True (bool); expected an integer",
        ),
        (
            "model: m.onnx\ncalibrate: {per-channel: 1}\n",
            "'calibrate.per-channel' is 1 (int); expected true or false",
        ),
        (
            "model: m.onnx\nbench: {backend: [ort-fp32, 3]}\n",
            "'bench.backend' is ['ort-fp32', 3] (list); expected a string or a list",
        ),
        ("model: nope.onnx\nbench: {backend: ort-fp32}\n", "'model' names '"),
        ("model: m.onnx\ncalibrate: {data: no-such-folder}\n", "'calibrate.data' names '"),
        (
            "model: m.onnx\n",
            "the recipe has no stage; give one or more of export, calibrate, bench, evaluate",
        ),
        ("- export\n- bench\n", "a recipe is a YAML mapping with keys model, summary, export"),
        ("model: m.onnx\nexport: [1, 2]\n", "'export' is [1, 2]; expected a mapping of options"),
        ("model: m.onnx\nbench: {backend: ort-fp32\n", "not valid YAML (line "),
        ("bench: {backend: ort-fp32}\n", "'bench' has no model; give 'bench.model' or a top-level 'model'"),
        ("model: m.onnx\nsummary: r.yaml\nbench: {backend: ort-fp32}\n", "'summary' would write over"),
        (
            "model: m.onnx\nevaluate: {scenarios: cross, random: 3}\n",
            "give 'evaluate.scenarios' or 'evaluate.random', not both",
        ),
    ],
)
def test_schema_errors_are_one_line_naming_the_key(
    tmp_path: Path, model_file: Path, body: str, message: str
) -> None:
    with pytest.raises(EdgeqError) as e:
        load_recipe(_write(tmp_path, body))
    text = str(e.value)
    assert message in text and "\n" not in text and text.startswith(str(tmp_path / "r.yaml"))


def test_paths_are_relative_to_the_recipe_and_options_take_either_spelling(
    tmp_path: Path, model_file: Path
) -> None:
    (tmp_path / "calib").mkdir()
    r = load_recipe(
        _write(
            tmp_path,
            "model: m.onnx\ncalibrate: {data: calib, per_channel: false, output: out/x.onnx}\n"
            "bench: {backend: [ort-fp32, ort-int8], slow-s: 1}\n",
        )
    )
    assert r.model == tmp_path / "m.onnx" and r.summary == tmp_path / "r.summary.json"
    assert r.stages["calibrate"] == {
        "data": tmp_path / "calib",
        "per-channel": False,
        "output": tmp_path / "out" / "x.onnx",
    }
    assert r.stages["bench"] == {"backend": ["ort-fp32", "ort-int8"], "slow-s": 1.0}


def test_cli_bad_recipe_exits_2_with_one_line(run_cli, tmp_path: Path, model_file: Path) -> None:  # type: ignore[no-untyped-def]
    code, out, err = run_cli(
        ["run", _write(tmp_path, "model: m.onnx\nbench: {backend: ort-fp32, steps: -}\n")]
    )
    assert (
        code == 2
        and err.startswith("error: ")
        and len(err.strip().splitlines()) == 1
        and "'bench.steps'" in err
    )
    code, _, err = run_cli(["run", tmp_path / "missing.yaml"])
    assert code == 2 and "does not exist" in err


def test_shipped_quickstart_recipe_is_valid() -> None:
    r = load_recipe(ROOT / "examples" / "quickstart.yaml")
    assert list(r.stages) == ["export", "calibrate", "bench", "evaluate"]
    assert r.model == ROOT / "edgeq" / "zoo" / "fcn-160-4l.pt"
    assert yaml.safe_load((ROOT / "examples" / "quickstart.yaml").read_text())["evaluate"]["runs"] == 1


@pytest.mark.slow
def test_small_pipeline_end_to_end(tmp_path: Path, run_cli) -> None:  # type: ignore[no-untyped-def]
    """export -> calibrate -> bench -> evaluate on an FCN 80-3L from initial weights, tiny sizes."""
    from edgeq.models.checkpoint import init_checkpoint
    from edgeq.runtime.onnx_meta import read_spec

    init_checkpoint(tmp_path / "ckpt" / "fcn.pt", "fcn-80-3l", seed=0)
    recipe = _write(
        tmp_path,
        (
            "model: ckpt/fcn.pt\nsummary: out/summary.json\n"
            "export: {output: out/fcn.onnx}\n"
            "calibrate: {images: 2, heldout: 1}\n"
            "bench: {backend: ort-int8, steps: 2, warmup: 0, cache: out/cache}\n"
            "evaluate: {backend: ort-int8, scenarios: cross, runs: 1, max-actions: 2}\n"
        ),
    )
    code, out, err = run_cli(["run", recipe, "--no-progress"])
    assert code == 0, err
    for stage in ("== export", "== calibrate", "== bench", "== evaluate", "wrote"):
        assert stage in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert list(summary["stages"]) == ["export", "calibrate", "bench", "evaluate"]
    assert summary["artifacts"] == [
        str(tmp_path / "out" / "fcn.onnx"),
        str(tmp_path / "out" / "fcn.int8.onnx"),
    ]
    assert read_spec(tmp_path / "out" / "fcn.int8.onnx")[1]["precision"] == "int8-qdq"
    assert summary["stages"]["bench"]["rows"][0]["backend"] == "ort-int8"
    runs = summary["stages"]["evaluate"]["scenarios"][0]["runs"]
    assert len(runs) == 1 and 1 <= runs[0]["actions"] <= 2
    assert not list((tmp_path / "out").glob(".*.tmp"))  # atomic writes left nothing behind


def test_stage_keys_are_the_options_fields() -> None:
    """Each stage's keys, kinds and defaults come from its options dataclass (read here with
    dataclasses.fields, independently of the recipe's reading)."""
    import dataclasses

    from edgeq.bench.options import BenchOptions
    from edgeq.quant.ptq import CalibrationOptions
    from edgeq.recipe import schema, stage_fields
    from edgeq.sim.eval_options import EvalOptions

    s = schema()
    for stage, cls, skip in (
        ("calibrate", CalibrationOptions, ()),
        ("bench", BenchOptions, ("model",)),
        ("evaluate", EvalOptions, ()),
    ):
        names = [f.name for f in dataclasses.fields(cls) if f.name not in skip]
        fields = stage_fields(stage)
        assert [name for name, _, _ in fields.values()] == names
        for f in dataclasses.fields(cls):
            if f.name in names and f.default is not dataclasses.MISSING:
                assert [d for n, _, d in fields.values() if n == f.name] == [f.default]
        assert s[stage]["model"] == "input" and set(fields) <= set(s[stage])
    assert s["calibrate"]["weights-7bit"] == "bool" and "reduce-range" not in s["calibrate"]
    assert s["bench"]["steps"] == "int" and s["bench"]["slow-s"] == "float" and s["bench"]["cache"] == "path"
    assert s["bench"]["refine-rows"] == "list" and s["evaluate"]["scenarios"] == "list"
    assert s["evaluate"]["refine"] == "refine" and s["calibrate"]["min-top1"] == "float"


def test_stage_values_are_checked_by_their_options_before_any_stage(tmp_path: Path, model_file: Path) -> None:
    for body, message in (
        ("bench: {backend: ort-fp32, steps: 0}", "'bench': steps=0 is not accepted"),
        ("evaluate: {runs: 0}", "'evaluate': runs must be an integer >= 1, got 0"),
        ("calibrate: {method: median}", "'calibrate': "),
    ):
        with pytest.raises(EdgeqError) as e:
            load_recipe(_write(tmp_path, f"model: m.onnx\n{body}\n"))
        assert message in str(e.value) and "\n" not in str(e.value)


def test_loading_a_recipe_imports_no_command_line_module(tmp_path: Path, model_file: Path) -> None:
    import subprocess
    import sys

    recipe = _write(tmp_path, "model: m.onnx\nbench: {backend: ort-fp32, steps: 3}\nevaluate: {runs: 1}\n")
    code = (
        "import sys; from edgeq.recipe import load_recipe, schema; load_recipe(sys.argv[1]); schema(); "
        "print(sorted(m for m in sys.modules if m.startswith('edgeq.cli') or m == 'typer'))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(recipe)], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"
