"""The CLI contract: one vocabulary, checks before work, progress in logs, the slow rule shown."""

from __future__ import annotations

import atexit
import io
import json
import shutil
import tempfile
from pathlib import Path

import pytest
import typer

from edgeq.cli.app import _share_options, app

FIX = Path(__file__).resolve().parents[1] / "fixtures"
# copies in a folder of their own: commands cache policy states and fp32 references beside their
# model, and a cache left beside the fixtures by one test must not change what another one sees
_HERE = Path(tempfile.mkdtemp(prefix="edgeq-contract-"))
atexit.register(shutil.rmtree, _HERE, True)
FP32, INT8 = (Path(shutil.copy(FIX / n, _HERE / n)) for n in ("tiny-160.onnx", "tiny-160.int8.onnx"))
#: Commands with nothing to write but their printed report still take -o (the report) and --json.


def _leaves():
    _share_options(app)
    root = typer.main.get_command(app)
    out = []

    def walk(cmd, path):
        subs = getattr(cmd, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, path + [name])
        else:
            out.append((path, cmd))

    walk(root, [])
    return out


def _opts(cmd):
    return {
        o for p in cmd.params for o in list(getattr(p, "opts", [])) + list(getattr(p, "secondary_opts", []))
    }


def test_every_command_takes_the_shared_vocabulary(run_cli) -> None:
    leaves = _leaves()
    assert len(leaves) >= 19
    for path, cmd in leaves:
        opts = _opts(cmd)
        for flag in ("--version", "--progress", "--no-progress", "--json"):
            assert flag in opts, (path, flag)
        assert "-o" in opts and "--output" in opts, path
        code, out, err = run_cli(path + ["-h"])
        assert code == 0 and "Usage: edgeq " + " ".join(path) in out, (path, err)
        code, out, _ = run_cli(path + ["--version"])
        assert code == 0 and out.startswith("edgeq "), path
    code, out, _ = run_cli(["--version"])
    assert code == 0 and out.strip().startswith("edgeq 0.")


def test_old_spellings_work_with_one_note(run_cli, tmp_path: Path) -> None:
    code, out, err = run_cli(["data", "synth", "-n", "2", "-o", tmp_path / "s", "--no-progress"])
    assert code == 0, err
    assert len(list((tmp_path / "s").glob("*.npz"))) == 2
    notes = [line for line in err.splitlines() if "deprecated" in line]
    assert len(notes) == 1 and "-n of 'edgeq data synth'" in notes[0] and "--images" in notes[0]
    code, out, err = run_cli(["bench", "--model", FP32, "--backend", "nope"])
    assert code == 2 and "give the model as the first argument" in err and "unknown backend 'nope'" in err


def test_json_dash_prints_json_on_stdout(run_cli, tmp_path: Path) -> None:
    code, out, err = run_cli(["info", "fcn-160-4l", "--json", "-"])
    assert code == 0, err
    assert json.loads(out)["macs_per_image"] == 872_655_520
    code, out, _ = run_cli(["backends", "-o", tmp_path / "b.json"])
    rows = json.loads((tmp_path / "b.json").read_text())["backends"]
    assert {r["name"] for r in rows} >= {"ort-fp32", "ort-int8", "trt-int8"} and "ort-fp32" in out


def _no_stage(err: str) -> None:
    for word in ("first step", "preparing", "rounds", "started", "calibrating"):
        assert word not in err, err


def test_a_missing_backend_fails_before_any_work(run_cli, monkeypatch, tmp_path: Path) -> None:
    from edgeq.runtime import backends

    monkeypatch.setattr(
        backends.BackendInfo,
        "why_not",
        lambda self: (
            None
            if self.name.startswith("ort")
            else "tensorrt is not installed (pip install 'edgeq[tensorrt]')"
        ),
    )
    code, out, err = run_cli(
        ["bench", FP32, "--backend", "ort-fp32,trt-int8", "--quantize", "--cache", tmp_path]
    )
    assert (
        code == 2
    )  # before any work: no stage line and an empty cache folder (below), whatever the machine's speed
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith("error: backend 'trt-int8' cannot start here: tensorrt is not installed")
    )
    _no_stage(err)
    assert not list(tmp_path.iterdir())  # nothing was calibrated or exported
    code, _, err = run_cli(["compare", FP32, INT8, "--backend-b", "openvino", "--data", "synth"])
    assert code == 2 and "backend 'openvino' cannot start here" in err
    _no_stage(err)


def test_missing_libraries_fail_before_any_work(run_cli, monkeypatch, tmp_path: Path) -> None:
    from edgeq.cli import preflight

    real = preflight.installed
    monkeypatch.setattr(
        preflight, "installed", lambda m: False if m in ("matplotlib", "pybullet") else real(m)
    )
    code, _, err = run_cli(
        ["bench", FP32, "--backend", "ort-fp32", "--plot", tmp_path / "b.png", "--cache", tmp_path]
    )
    assert code == 2 and "matplotlib is not installed (needed for --plot)" in err and "edgeq[tools]" in err
    _no_stage(err)
    code, _, err = run_cli(["evaluate", FP32, "--runs", "1"])
    assert code == 2 and "pybullet is not installed" in err and "edgeq[sim]" in err
    code, _, err = run_cli(["compare", FP32, INT8, "--data", "sim", "--images", "2"])
    assert code == 2 and "--data sim rolls out policy states" in err and "--data synth" in err
    _no_stage(err)
    # the robot default: no simulator, so compare's --data falls back to synthetic tabletops, with a note
    code, out, err = run_cli(["compare", FP32, INT8, "--images", "3", "--no-progress"])
    assert code == 0, err
    assert "--data defaults to synth here" in err and "top-1" in out


def test_no_disk_space_fails_before_any_work(run_cli, monkeypatch, tmp_path: Path) -> None:
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 10**6, 10**6))
    code, _, err = run_cli(["data", "synth", "--images", "100", "-o", tmp_path / "s"])
    assert code == 2 and "100 heightmaps needs about" in err and "free some space" in err
    assert not (tmp_path / "s").exists()


def test_bench_never_changes_precision_unasked(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli(["bench", FP32, "--backend", "ort-int8", "--cache", tmp_path])
    assert code == 2 and "'tiny-160.onnx' is fp32" in err and "--quantize" in err
    _no_stage(err)
    code, out, err = run_cli(
        [
            "bench",
            FP32,
            "--steps",
            "2",
            "--warmup",
            "0",
            "--cache",
            tmp_path,
            "--no-progress",
            "--json",
            tmp_path / "b.json",
        ]
    )
    assert code == 0, err
    assert "auto chose" in err
    row = json.loads((tmp_path / "b.json").read_text())["rows"][0]
    assert row["precision"] == "fp32" and Path(row["file"]) == FP32 and row["steps"] == 2 and not row["slow"]


def test_the_slow_rule_is_shown_in_table_and_json(tmp_path: Path) -> None:
    from edgeq.bench import format_table, run_bench
    from edgeq.bench.options import BenchOptions

    rep = run_bench(
        "ort-fp32",
        BenchOptions(model=FP32, steps=5, warmup=0, steps_slow=2, slow_s=0.0, scenes=2, cache=tmp_path),
    )
    row = rep.rows[0]
    assert row.slow and row.steps == 2 and row.steps_requested == 5
    table = format_table(rep)
    assert (
        " 2*" in table
        and "* slow rule: first step > 0.0 s, so ort-fp32 timed 2 quiet steps instead of --steps 5" in table
    )
    assert rep.to_dict()["rows"][0]["slow"] is True


def test_progress_in_a_log_is_plain_lines_with_count_rate_and_eta(monkeypatch) -> None:
    from edgeq import progress

    log = io.StringIO()  # not a terminal
    clock = [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    monkeypatch.setenv("EDGEQ_PROGRESS_EVERY", "5")
    with progress.Bar("calibrating (percentile)", 100, stream=log) as bar:
        for _ in range(100):
            clock[0] += 0.5  # 2 items a second
            bar.advance(1)
    lines = log.getvalue().splitlines()
    assert lines[0] == "calibrating (percentile): started, 0/100"
    assert lines[1] == "calibrating (percentile): 10/100 (10%), 2/s, elapsed 0:05, ETA 0:45"
    assert len(lines) == 1 + 10 and lines[-1].startswith(
        "calibrating (percentile): 100/100 (100%), 2/s, elapsed 0:50"
    )
    progress.set_enabled(False)
    try:
        quiet = io.StringIO()
        with progress.Bar("x", 3, stream=quiet) as bar:
            bar.advance(3)
        assert quiet.getvalue() == ""
    finally:
        progress.set_enabled(True)


def test_a_command_in_a_log_shows_its_progress_lines(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli(["data", "synth", "--images", "3", "-o", tmp_path / "s"])
    assert code == 0
    assert "synth seed 0: started, 0/3" in err and "synth seed 0: 3/3 (100%)" in err
    code, _, err = run_cli(["data", "synth", "--images", "3", "-o", tmp_path / "t", "--no-progress"])
    assert code == 0 and err == ""


def test_tables_are_not_cut_in_a_log() -> None:
    from rich.table import Table

    from edgeq.cli.sim_cmds import render

    t = Table(title="t")
    for i in range(12):
        t.add_column(f"a long column name {i}")
    t.add_row(*[f"value {i}" for i in range(12)])
    text = render(t)
    assert all(f"a long column name {i}" in text for i in range(12))
    assert max(len(line) for line in text.splitlines()) > 200


def test_a_library_error_names_the_parameter_and_the_cli_prints_the_flag(run_cli, tmp_path: Path) -> None:
    """A library message names the library's parameters (``heldout=N``), never a flag;
    the CLI prints each as the flag of the command that sets it (``--heldout N``)."""
    import pytest

    from edgeq.bench import parse_entries, run_bench
    from edgeq.bench.options import BenchOptions
    from edgeq.errors import EdgeqError
    from edgeq.quant.ptq import CalibrationOptions

    with pytest.raises(EdgeqError) as e:
        CalibrationOptions(min_top1=0.9, heldout=0).check()
    assert str(e.value) == "min_top1 / max_regret_p99 need held-out heightmaps; give heldout=N > 0"
    assert "--" not in str(e.value)
    out = tmp_path / "x.onnx"
    code, _, err = run_cli(["calibrate", FP32, "--min-top1", "0.9", "--heldout", "0", "-o", out])
    assert code == 2 and not out.exists()
    assert err.strip() == (
        "error: --min-top1 / --max-regret-p99 need held-out heightmaps; give --heldout N > 0"
    )
    code, _, err = run_cli(["calibrate", FP32, "--min-top1", "95", "-o", out])
    assert code == 2 and err.strip() == "error: --min-top1 95.0 must be a fraction in [0, 1] (e.g. 0.95)"
    # a switch: quantize=True is --quantize; a parameter the CLI names otherwise: backends is --backend
    with pytest.raises(EdgeqError, match=r"or quantize=True to time"):
        run_bench("ort-int8", BenchOptions(model=FP32, cache=tmp_path))
    with pytest.raises(EdgeqError, match=r"e\.g\. backends=ort-fp32,ort-int8$"):
        parse_entries(",", str(FP32))
    code, _, err = run_cli(["bench", FP32, "--backend", "ort-int8", "--cache", tmp_path])
    assert code == 2 and "or --quantize to time" in err and "quantize=True" not in err
    code, _, err = run_cli(["bench", FP32, "--backend", ",", "--cache", tmp_path])
    assert code == 2 and "e.g. --backend ort-fp32,ort-int8" in err, err


def test_cli_message_turns_only_the_named_parameters_into_flags() -> None:
    from edgeq.cli.common import cli_message, subcommand
    from edgeq.errors import EdgeqError

    _share_options(app)
    root = typer.main.get_command(app)

    def say(names, message, params):
        return cli_message(EdgeqError(message, params=params), subcommand(root, names), " ".join(names))

    msg = "'/runs/refine/m.onnx' exists: give refine=0; refine.onnx stays"
    assert (
        say(["calibrate"], msg, ("refine",))
        == "'/runs/refine/m.onnx' exists: give --refine 0; refine.onnx stays"
    )
    assert say(["calibrate"], "or give progress=False", ("progress",)) == "or give --no-progress"
    assert say(["qat"], "give data_dir or sim=True", ("data_dir", "sim")) == "give --data or --sim"
    assert say(["train"], "choose another run_dir", ("run_dir",)) == "choose another --output"
    assert say(["train-pushes"], "0 <= start < end", ("start", "end")) == "0 <= --from < --to"
    assert say(["bench"], "one of model=PATH or arch=NAME", ("model", "arch")) == "one of PATH or --arch NAME"
    # build-engine: the TensorRT builder's parameters under their flags
    from edgeq.runtime.trt.build import resolve_int8_mode

    with pytest.raises(EdgeqError) as e:
        resolve_int8_mode("fp16", "explicit", "fp32", None)
    assert str(e.value) == "int8_mode=explicit applies to precision=int8 only"
    got = cli_message(e.value, subcommand(root, ["build-engine"]), "build-engine")
    assert got == "--int8-mode explicit applies to --precision int8 only"
    assert (
        say(["build-engine"], "batch_opt=17 is not accepted; use dla_core", ("batch_opt", "dla_core"))
        == "--refine 17 is not accepted; use --dla"
    )
    # a recipe (edgeq run) sets the library's parameters by their names: they stay
    assert say(["run"], "give heldout=N > 0", ("heldout",)) == "give heldout=N > 0"
    assert say(["calibrate"], "give heldout=N > 0", ()) == "give heldout=N > 0"
