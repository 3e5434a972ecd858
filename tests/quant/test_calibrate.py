"""`edgeq calibrate`: QDQ INT8 from heightmaps, metadata kept, fidelity printed; bad input exits 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from edgeq.data import SynthSource, write_heightmaps
from edgeq.data.readers import write_npz_heightmap
from edgeq.quant import HeightmapCalibrationReader, head_nodes
from edgeq.runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec
from edgeq.runtime.preprocess import Preprocessor
from edgeq.runtime.refine import Mode


def test_calibrate_fcn_160_4l(fp32_model: Path, tmp_path: Path, run_cli) -> None:
    model = tmp_path / "fcn.onnx"
    shutil.copy(fp32_model, model)
    # min-max: the default percentile's histograms cost more time than the test needs
    code, out, err = run_cli(
        [
            "calibrate",
            model,
            "--data",
            "synth",
            "--images",
            "8",
            "--heldout",
            "2",
            "--seed",
            "3",
            "--method",
            "minmax",
        ]
    )
    assert code == 0, err
    q = tmp_path / "fcn.int8.onnx"  # default: beside the input
    proto = onnx.load(str(q))
    ops = [n.op_type for n in proto.graph.node]
    assert ops.count("QuantizeLinear") > 0 and ops.count("DequantizeLinear") > 0
    spec, info = read_spec(q)
    spec32, info32 = read_spec(model)
    assert (
        spec == spec32
        and info["precision"] == "int8-qdq"
        and info["source_sha256"] == info32["source_sha256"]
    )
    c = info["calibration"]
    assert (c["method"], c["images"], c["seed"], c["per_channel"], c["heldout"]) == ("minmax", 8, 3, True, 2)
    assert c["data"].startswith("synthetic") and c["excluded_nodes"] == head_nodes(onnx.load(str(model)))
    # the head stays float: its weights are a plain initializer, not a DequantizeLinear output
    head = [n for n in proto.graph.node if n.name in c["excluded_nodes"]]
    inits = {t.name for t in proto.graph.initializer}
    assert len(head) == 1 and head[0].op_type == "Conv" and head[0].input[1] in inits
    # runs in ORT and stays close to fp32 on a realistic batch
    x = Preprocessor(spec)(*SynthSource(1, seed=99)[0])
    y8 = ort.InferenceSession(str(q), providers=["CPUExecutionProvider"]).run([OUTPUT_NAME], {INPUT_NAME: x})[
        0
    ]
    y32 = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).run(
        [OUTPUT_NAME], {INPUT_NAME: x}
    )[0]
    assert y8.shape == (16, 2, 20, 20) and np.abs(y8 - y32).max() < 0.1 * (y32.max() - y32.min())
    assert "decision fidelity" in out and "top-1 action agreement" in out and "on 2 held-out" in out
    assert info["target"] == "tensorrt" and c["activations"] == "int8-sym" and info["fidelity"]["images"] == 2
    assert "fidelity_gate" not in info  # no gate asked


def test_reader_feeds_what_inference_sees_and_rewinds(fp32_model: Path) -> None:
    spec, _ = read_spec(fp32_model)
    src = SynthSource(5, seed=2)
    seen = []
    reader = HeightmapCalibrationReader(src, [4, 1], spec, on_image=seen.append)
    first = [reader.get_next()[INPUT_NAME] for _ in range(2)]
    assert reader.get_next() is None and len(seen) == 2
    pre = Preprocessor(spec)
    assert np.array_equal(first[0], pre(*src[4])) and np.array_equal(first[1], pre(*src[1]))
    assert first[0].shape == (16, 4, 160, 160)
    reader.rewind()
    assert np.array_equal(reader.get_next()[INPUT_NAME], first[0])
    reader.set_range(1, 2)
    assert np.array_equal(reader.get_next()[INPUT_NAME], first[1]) and reader.get_next() is None


@pytest.fixture
def workdir(fp32_model: Path, tmp_path: Path) -> Path:
    shutil.copy(fp32_model, tmp_path / "fcn.onnx")
    return tmp_path


def _nothing_written(d: Path) -> bool:
    return not list(d.rglob("*.int8.onnx")) and not list(d.rglob(".*.tmp"))


def test_too_few_images(workdir: Path, run_cli) -> None:
    write_heightmaps(workdir / "npz", [SynthSource(3, seed=0)[i] for i in range(3)])
    code, _, err = run_cli(["calibrate", workdir / "fcn.onnx", "--images", "5", "--data", workdir / "npz"])
    assert code == 2 and "asked for 5 heightmaps but npz folder" in err and "has only 3" in err
    assert len(err.strip().splitlines()) == 1 and _nothing_written(workdir)


def test_empty_folder(workdir: Path, run_cli) -> None:
    (workdir / "empty").mkdir()
    code, _, err = run_cli(["calibrate", workdir / "fcn.onnx", "--images", "2", "--data", workdir / "empty"])
    assert code == 2 and "is empty" in err and _nothing_written(workdir)


def test_non_image_file_is_named(workdir: Path, run_cli) -> None:
    write_heightmaps(workdir / "log", [SynthSource(3, seed=0)[i] for i in range(3)], fmt="vpg")
    (workdir / "log" / "data" / "depth-heightmaps" / "000001.0.depth.png").write_text("not an image")
    code, _, err = run_cli(
        ["calibrate", workdir / "fcn.onnx", "--images", "3", "--heldout", "0", "--data", workdir / "log"]
    )
    assert code == 2 and "000001.0.depth.png" in err and _nothing_written(workdir)


def test_mixed_sizes_are_named(workdir: Path, run_cli) -> None:
    src = SynthSource(3, seed=0)
    d = workdir / "npz"
    for i in range(3):
        c, dep = src[i]
        if i == 2:
            c, dep = c[:200, :200].copy(), dep[:200, :200].copy()
        write_npz_heightmap(d / f"{i}.npz", c, dep)
    code, _, err = run_cli(
        ["calibrate", workdir / "fcn.onnx", "--images", "3", "--heldout", "0", "--data", d]
    )
    assert code == 2 and "2.npz': heightmap is 200x200" in err and _nothing_written(workdir)


def test_non_onnx_input(tmp_path: Path, run_cli) -> None:
    (tmp_path / "model.onnx").write_text("hello")
    code, _, err = run_cli(["calibrate", tmp_path / "model.onnx", "--images", "2"])
    assert code == 2 and "not a loadable ONNX model" in err and _nothing_written(tmp_path)
    code, _, err = run_cli(["calibrate", tmp_path / "nope.onnx", "--images", "2"])
    assert code == 2 and "does not exist" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--method", "entropi"], "did you mean 'entropy'"),
        (["--images", "0"], "must be a whole number >= 1"),
        (["--activations", "int4"], "unknown activation type"),
        (["--target", "jetson"], "unknown target 'jetson'"),
        (["--activations", "uint8"], "does not run on TensorRT"),
        (["--min-top1", "95"], "must be a fraction in [0, 1]"),
        (["--min-top1", "0.9", "--heldout", "0"], "need held-out heightmaps"),
    ],
)
def test_bad_options(args, message, workdir: Path, run_cli) -> None:
    code, _, err = run_cli(["calibrate", workdir / "fcn.onnx", *args])
    assert code == 2 and message in err and _nothing_written(workdir)


def test_interrupted_calibration_keeps_previous_file(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    dest = workdir / "fcn.int8.onnx"
    dest.write_bytes(b"previous int8 model")
    real_save = onnx.save

    def save_then_die(proto, path, *a, **k):
        real_save(proto, path, *a, **k)
        if str(path).endswith(".tmp"):  # the final artifact: cut it short, then "crash"
            with open(path, "r+b") as f:
                f.truncate(100)
            raise OSError("disk full")

    monkeypatch.setattr(onnx, "save", save_then_die)
    with pytest.raises(OSError, match="disk full"):
        calibrate(workdir / "fcn.onnx", None, CalibrationOptions(images=2, heldout=0, method="minmax"))
    assert dest.read_bytes() == b"previous int8 model"
    assert not list(workdir.glob(".*.tmp"))


def test_calibration_facts_json(fp32_model: Path, tmp_path: Path) -> None:
    from edgeq.quant.ptq import CalibrationOptions, calibrate, result_dict

    npz = tmp_path / "npz"
    write_heightmaps(npz, [SynthSource(2, seed=5)[i] for i in range(2)])
    r = calibrate(
        fp32_model, npz, CalibrationOptions(images=2, heldout=2, per_channel=False), tmp_path / "q.onnx"
    )
    d = result_dict(r)
    c = json.loads(json.dumps(d))["info"]["calibration"]
    assert c["per_channel"] is False and c["method"] == "minmax"  # the default
    assert r.info["calibration"]["data"] == f"npz folder '{npz}'" and r.fidelity is None
    assert "fidelity skipped" in r.note  # both went into calibration: nothing held out


def test_cli_defaults_are_the_library_defaults() -> None:
    """``edgeq calibrate``'s defaults (range method, held-out states, refinement coverage) are the
    library's, and the coverage is the one the runtime's bounds are documented for."""
    import inspect

    from edgeq.cli.export_cmds import calibrate_cmd
    from edgeq.quant.ptq import CalibrationOptions
    from edgeq.runtime.refine import DEFAULT_COVERAGE

    flags = {k: v.default.default for k, v in inspect.signature(calibrate_cmd).parameters.items()}
    lib = CalibrationOptions()
    assert (flags["method"], flags["heldout"], flags["refine_coverage"]) == (
        lib.method,
        lib.heldout,
        lib.refine_coverage,
    )
    assert lib.refine_coverage == DEFAULT_COVERAGE and lib.method == "minmax"


def test_target_cpu_writes_uint8_activations_and_says_so(fp32_model: Path, tmp_path: Path) -> None:
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    r = calibrate(
        fp32_model,
        "synth",
        CalibrationOptions(images=2, heldout=0, method="minmax", target="cpu"),
        tmp_path / "cpu.onnx",
    )
    _, info = read_spec(r.path)
    assert info["target"] == "cpu" and info["calibration"]["activations"] == "uint8"
    proto = onnx.load(str(r.path))
    inits = {t.name: t for t in proto.graph.initializer}
    zero_types = {
        inits[n.input[2]].data_type
        for n in proto.graph.node
        if n.op_type == "QuantizeLinear" and len(n.input) > 2 and n.input[2] in inits
    }
    assert zero_types == {
        onnx.TensorProto.UINT8
    }  # activations only get QuantizeLinear; weights are int8 constants


def test_gate_fails_with_exit_1_keeps_the_file_and_marks_it(
    fp32_model: Path, tmp_path: Path, run_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fidelity the gate sees is a real measurement of a copy known to fail: -Q (test_fidelity)."""
    import importlib

    from edgeq.quant.fidelity import CompareOptions, compare

    from .test_fidelity import _shifted

    negated = compare(
        fp32_model,
        _shifted(fp32_model, tmp_path / "neg.onnx", np.zeros(2), -1.0),
        CompareOptions(images=2, data=SynthSource(2, seed=5)),
    )
    assert negated.top1 == 0.0
    cal = importlib.import_module("edgeq.quant.ptq")  # the module, not the function edgeq.quant exports
    monkeypatch.setattr(
        cal,
        "measure_modes",
        lambda *a, **k: ({"int8": negated}, [{"gap": 0.0, "rank": 0, "pixel_gap": 0.0}] * 2),
    )
    out_file = tmp_path / "gated.onnx"
    args = [
        "calibrate",
        fp32_model,
        "--data",
        "synth",
        "--images",
        "2",
        "--heldout",
        "2",
        "--method",
        "minmax",
        "-o",
        out_file,
    ]
    code, out, err = run_cli(args + ["--min-top1", "0.5", "--max-regret-p99", "0.01"])
    assert code == 1, err
    _, info = read_spec(out_file)  # kept, and marked
    gate = info["fidelity_gate"]
    assert gate["passed"] is False and gate["min_top1"] == 0.5 and gate["top1"] == 0.0
    assert (
        "fidelity gate FAILED" in out and "top-1 0.0% < 50.0%" in out and "regret p99 100.00% > 1.00%" in out
    )
    code, out, err = run_cli(args + ["--min-top1", "0.0"])
    assert code == 0 and read_spec(out_file)[1]["fidelity_gate"]["passed"] is True and "gate passed" in out


def test_float_twin_is_named_copied_and_guarded(fp32_model: Path, tmp_path: Path, run_cli) -> None:
    """The INT8 file names its fp32 source as its float twin (name + sha256 + adaptive bound);
    written elsewhere, the twin is copied beside it; a different file of that name is refused
    before any work; --refine 0 names none."""
    from edgeq.fileio import file_sha256
    from edgeq.runtime import Runtime

    out = tmp_path / "deploy" / "q.onnx"
    out.parent.mkdir()
    args = [
        "calibrate",
        fp32_model,
        "--data",
        "synth",
        "--images",
        "4",
        "--heldout",
        "4",
        "--method",
        "minmax",
    ]
    code, text, err = run_cli(args + ["-o", out])
    assert code == 0, err
    _, info = read_spec(out)
    r = info["refine"]
    twin = out.parent / fp32_model.name
    assert r["float_model"] == fp32_model.name and r["float_sha256"] == file_sha256(
        fp32_model
    ) == file_sha256(twin)
    assert (
        r["default"] == "cells" and r["bound_states"] == 4 and r["bound"] >= r["gap_p95"] >= r["gap_p50"] >= 0
    )
    assert r["max_rotations"] == min(16, r["rank_max"] + 1)  # 4 states at 0.995: the largest rank, + 1
    assert r["bound"] == r["gap_max"] and r["coverage"] == 0.995  # the default coverage
    c = r["cells"]  # the tiny net is a chain of convs: it has a cells graph, beside the output
    assert (
        c["quantile"] == c["pixel_gap_max"]  # 4 states: the largest, times the margin
        and c["bound"] == c["pixel_gap_max"] * c["margin"] == c["pixel_gap_max"] * 1.5
        and c["cap"] == min(16, r["max_rotations"] + 1)
        and c["states"] == 4
    )
    assert c["sha256"] == file_sha256(out.parent / c["model"])
    modes = info["fidelity_refined"]
    assert set(modes) == {
        "rotations k=1",
        "rotations k=2",
        "rotations k=4",
        "rotations adaptive",
        "cells",
        "fp32 twin",
    }
    assert modes["rotations k=4"]["float_work_mean"] == 4 and "float twin" in text and "cells" in text
    with Runtime(out, backend="ort-int8") as rt:
        assert rt.refine_mode == Mode("cells", bound=c["bound"], cap=c["cap"])
    # another file under the twin's name beside a new output: refused before work, left as it was
    other = tmp_path / "other" / "q.onnx"
    other.parent.mkdir()
    (other.parent / fp32_model.name).write_bytes(b"not this model")
    code, text, err = run_cli(args + ["-o", other])
    assert code == 2 and "exists and is not" in err and len(err.strip().splitlines()) == 1
    assert (other.parent / fp32_model.name).read_bytes() == b"not this model" and not other.exists()
    # --refine 0: plain INT8, no twin named
    plain = tmp_path / "plain" / "q.onnx"
    plain.parent.mkdir()
    code, text, err = run_cli(args + ["-o", plain, "--refine", "0"])
    assert code == 0, err
    assert "refine" not in read_spec(plain)[1] and not (plain.parent / fp32_model.name).exists()
