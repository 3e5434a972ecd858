"""The bad-input corpus (issue 16): every case is a row of one table, run in-process.

Each row: a command line (or a Python call), the exit status it must end with (2: a one-line
``error:``; 0: valid input that must work), words the line must contain, and the files it may
create. Around every row every file in the test folder (which is also the current folder, so a
library dropping scratch files into the cwd is caught) is hashed before and after: no command may
change a file it read, nor leave anything behind.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
from pathlib import Path
from typing import Any, Callable, Dict, List, NamedTuple, Sequence, Tuple, Union

import numpy as np
import pytest

from edgeq.errors import EdgeqError

onnx = pytest.importorskip("onnx")
torch = pytest.importorskip("torch")

FIXTURES = Path(__file__).parent / "fixtures"
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


# -- the test folder ---------------------------------------------------------------------------
def _with_spec(src: Path, dest: Path, change: Callable[[Dict[str, Any]], None], info: Any = None) -> Path:
    """A copy of ``src`` whose edgeq.spec JSON is edited by ``change`` (and edgeq.info replaced)."""
    proto = onnx.load(str(src))
    for e in proto.metadata_props:
        if e.key == "edgeq.spec":
            d = json.loads(e.value)
            change(d)
            e.value = json.dumps(d)
        elif e.key == "edgeq.info" and info is not None:
            e.value = json.dumps(info)
    onnx.save(proto, str(dest))
    return dest


def _set(**kw: Any) -> Callable[[Dict[str, Any]], None]:
    return lambda d: d.update(kw)


def _add_graph(dest: Path, props: Sequence[Any], two_inputs: bool = False) -> Path:
    """An Add graph (not a Q-network) carrying a real edgeq spec: (N,4,160,160) -> same shape."""
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("heightmaps", TensorProto.FLOAT, ["N", 4, 160, 160])
    y = helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", 4, 160, 160])
    if two_inputs:
        b = helper.make_tensor_value_info("b", TensorProto.FLOAT, ["N", 4, 160, 160])
        graph = helper.make_graph([helper.make_node("Add", ["heightmaps", "b"], ["q"])], "add", [x, b], [y])
    else:
        one = helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])
        graph = helper.make_graph([helper.make_node("Add", ["heightmaps", "one"], ["q"])], "add", [x], [y], [one])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for p in props:
        e = model.metadata_props.add()
        e.key, e.value = p.key, p.value
    onnx.save(model, str(dest))
    return dest


def _dynamic_dims(src: Path, dest: Path, input_size: int) -> Path:
    """``src`` with symbolic H, W on its input and output, and a spec claiming ``input_size``."""
    proto = onnx.load(str(src))
    for v in list(proto.graph.input) + list(proto.graph.output):
        dims = v.type.tensor_type.shape.dim
        for i, name in ((0, "n"), (2, "h"), (3, "w")):
            dims[i].dim_param = name
    onnx.save(proto, str(dest))
    return _with_spec(dest, dest, _set(input_size=input_size))


def _sealed_and_flipped(src: Path, sealed: Path, flipped: Path) -> None:
    from edgeq.runtime.digest import seal

    proto = onnx.load(str(src))
    seal(proto)
    onnx.save(proto, str(sealed))
    raw = bytearray(sealed.read_bytes())
    weight = max(proto.graph.initializer, key=lambda t: len(t.raw_data)).raw_data
    at = bytes(raw).find(weight) + len(weight) // 2
    raw[at] ^= 0x10
    flipped.write_bytes(bytes(raw))


def _fuzzed_checkpoints(ckpt: Path, folder: Path) -> List[str]:
    """Random bytes, a truncated file, flipped bytes, and torch zips with a garbled pickle."""
    names = []
    rng = random.Random(16)
    (folder / "random.pt").write_bytes(bytes(rng.randrange(256) for _ in range(3000)))
    raw = ckpt.read_bytes()
    (folder / "truncated.pt").write_bytes(raw[: len(raw) // 2])
    names += ["random.pt", "truncated.pt"]
    for i in range(3):
        b = bytearray(raw)
        for _ in range(20):
            j = rng.randrange(len(b))
            b[j] ^= 1 << rng.randrange(8)
        (folder / f"flipped{i}.pt").write_bytes(bytes(b))
        names.append(f"flipped{i}.pt")
    small = folder / "small.pt"
    torch.save({"format": "edgeq-checkpoint", "version": 1, "arch": "fcn-80-3l", "spec": {"x": [1, 2, 3]}}, small)
    zraw = small.read_bytes()
    start = zraw.find(b"data.pkl") + 8
    for i in range(6):  # garble bytes inside the pickle stream: IndexError, KeyError, UnpicklingError ...
        b = bytearray(zraw)
        for _ in range(3):
            j = rng.randrange(start + 30, start + 200)
            b[j] = rng.randrange(256)
        (folder / f"pickle{i}.pt").write_bytes(bytes(b))
        names.append(f"pickle{i}.pt")
    small.unlink()
    return names


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edgeq.models import create_model
    from edgeq.models.checkpoint import DIGEST_KEY, init_checkpoint, weights_digest

    d = tmp_path_factory.mktemp("corpus")
    m = shutil.copy(FIXTURES / "tiny-160.onnx", d / "m.onnx")
    shutil.copy(FIXTURES / "tiny-160.int8.onnx", d / "m.int8.onnx")
    m = Path(m)
    ckpt = init_checkpoint(d / "c.pt", "fcn-80-3l")
    shutil.copy(ckpt, d / "c.onnx")  # a checkpoint named .onnx
    os.symlink("m.onnx", d / "link.json")
    os.link(m, d / "hard.json")
    (d / "dir.json").mkdir()
    (d / "dir.json" / "keep").write_text("x")
    _with_spec(m, d / "nan.onnx", _set(resolution=float("nan")))
    _with_spec(m, d / "float-size.onnx", _set(input_size=160.0))
    _with_spec(m, d / "str-size.onnx", _set(input_size="160"))
    _with_spec(m, d / "str-workspace.onnx", _set(workspace="[[0,1],[0,1],[0,1]]"))
    _with_spec(m, d / "short-mean.onnx", _set(color_mean=[0.5]))
    _with_spec(m, d / "zero-out.onnx", _set(output_size=0))
    _with_spec(m, d / "huge.onnx", _set(input_size=100000))
    _with_spec(m, d / "huge-map.onnx", _set(heightmap_size=[60000, 60000]))
    _with_spec(m, d / "zero-std.onnx", _set(color_std=[0.2, 0.0, 0.2]))
    _with_spec(m, d / "info-list.onnx", _set(), info=["precision", "fp32"])
    _with_spec(m, d / "claims-80.onnx", _set(input_size=80))
    _dynamic_dims(m, d / "dyn-claims-80.onnx", 80)
    props = onnx.load(str(m)).metadata_props
    _add_graph(d / "add.onnx", props)
    _add_graph(d / "add2.onnx", props, two_inputs=True)
    _sealed_and_flipped(m, d / "sealed.onnx", d / "sealed-flipped.onnx")
    _fuzzed_checkpoints(ckpt, d)
    # a checkpoint whose spec input size disagrees with its architecture (digest recomputed:
    # the arch check, not the digest, must catch it)
    obj = torch.load(ckpt, weights_only=True)
    obj["spec"]["input_size"] = 160
    obj[DIGEST_KEY] = weights_digest(obj["arch"], obj["spec"], obj["state_dict"])
    torch.save(obj, d / "spec-vs-arch.pt")
    # a checkpoint with a digest that no longer matches its weights
    obj = torch.load(ckpt, weights_only=True)
    first = sorted(obj["state_dict"])[0]
    obj["state_dict"][first] = obj["state_dict"][first] + 1
    torch.save(obj, d / "tampered.pt")
    # a VPG-style bare state dict is not built here (its net is 113 MB); models tests cover it
    del create_model
    return d


def _hashes(folder: Path) -> Dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(folder))] = "link:" + os.readlink(p)
        elif p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[str(p.relative_to(folder))] = "dir"
    return out


# -- the table ---------------------------------------------------------------------------------
class Case(NamedTuple):
    id: str
    run: Union[List[str], Callable[[Path], Any]]  # argv of `edgeq`, or a call on the corpus folder
    code: int  # 2: one-line error; 0: must succeed
    words: Tuple[str, ...] = ()
    creates: Tuple[str, ...] = ()  # files a successful row may add


BENCH = ["bench", "-b", "ort-fp32", "--steps", "1", "--warmup", "0"]

CLI_CASES = [
    # no command writes over its input (the five) ...
    Case("bench-json-is-model", BENCH + ["--model", "m.onnx", "--json", "m.onnx"], 2, ("--json", "is the input")),
    Case("bench-plot-is-model", BENCH + ["--model", "m.onnx", "--plot", "m.onnx"], 2, ("--plot", "is the input")),
    Case("compare-json-is-a", ["compare", "m.onnx", "m.int8.onnx", "--json", "m.onnx"], 2, ("is the input",)),
    Case("evaluate-json-is-model", ["evaluate", "m.onnx", "--json", "m.onnx"], 2, ("is the input",)),
    Case("export-over-its-checkpoint", ["export", "c.onnx", "-o", "c.onnx"], 2, ("is the input", "c.onnx")),
    Case("calibrate-over-its-model", ["calibrate", "m.onnx", "-o", "m.onnx"], 2, ("is the input",)),
    # ... nor through a symlink or a hard link
    Case("json-symlink-to-model", ["compare", "m.onnx", "m.int8.onnx", "--json", "link.json"], 2, ("is the input",)),
    Case("json-hardlink-to-model", ["compare", "m.onnx", "m.int8.onnx", "--json", "hard.json"], 2, ("is the input",)),
    Case("bench-json-symlink", BENCH + ["--model", "m.onnx", "--json", "link.json"], 2, ("is the input",)),
    Case("two-outputs-one-file", BENCH + ["--model", "m.onnx", "--json", "x.json", "--plot", "x.json"], 2, ("same file",)),
    # suffixes
    Case("init-over-onnx", ["init", "-o", "m.onnx"], 2, ("-o", "must end in .pt")),
    Case("bench-plot-not-png", BENCH + ["--model", "m.onnx", "--plot", "p.jpg"], 2, ("must end in .png",)),
    Case("compare-json-not-json", ["compare", "m.onnx", "m.int8.onnx", "--json", "r.txt"], 2, ("must end in .json",)),
    Case("export-not-onnx", ["export", "c.pt", "-o", "x.pt"], 2, ("must end in .onnx",)),
    Case("calibrate-not-onnx", ["calibrate", "m.onnx", "-o", "q.engine"], 2, ("must end in .onnx",)),
    Case("train-plot-not-png", ["train-plot", ".", "-o", "m.onnx"], 2, ("must end in .png",)),
    Case("build-engine-not-engine", ["build-engine", "m.onnx", "-o", "e.onnx"], 2, ("must end in .engine",)),
    Case("qat-not-onnx", ["qat", "c.pt", "-o", "q.pt"], 2, ("must end in .onnx",)),
    # output paths the OS refuses: all before any work
    Case("output-under-a-file", ["compare", "m.onnx", "m.int8.onnx", "--json", "m.onnx/r.json"], 2, ("which is a file",)),
    Case("output-is-a-folder", ["compare", "m.onnx", "m.int8.onnx", "--json", "dir.json"], 2, ("is a folder",)),
    Case("output-in-proc", BENCH + ["--model", "m.onnx", "--json", "/proc/edgeq.json"], 2, ("cannot write in folder", "/proc")),
    Case("export-in-proc", ["export", "c.pt", "-o", "/proc/x.onnx"], 2, ("cannot write in folder",)),
    Case("folder-output-is-file", ["data", "synth", "-n", "1", "-o", "m.onnx"], 2, ("is a file",)),
    Case("bench-cache-is-file", BENCH + ["--model", "m.onnx", "--cache", "m.int8.onnx"], 2, ("--cache", "is a file")),
    # specs of the wrong type or range: the field and what is accepted
    Case("nan-resolution-bench", BENCH + ["--model", "nan.onnx"], 2, ("resolution nan", "> 0")),
    Case("nan-resolution-evaluate", ["evaluate", "nan.onnx", "--random", "1"], 2, ("resolution nan",)),
    Case("nan-resolution-calibrate", ["calibrate", "nan.onnx", "-o", "q.onnx"], 2, ("resolution nan",)),
    Case("float-size", BENCH + ["--model", "float-size.onnx"], 2, ("input_size 160.0", "whole number")),
    Case("string-size", BENCH + ["--model", "str-size.onnx"], 2, ("input_size '160'", "whole number")),
    Case("string-workspace", BENCH + ["--model", "str-workspace.onnx"], 2, ("workspace", "3 pairs")),
    Case("short-color-mean", BENCH + ["--model", "short-mean.onnx"], 2, ("color_mean [0.5]", "3 finite")),
    Case("zero-output-size", BENCH + ["--model", "zero-out.onnx"], 2, ("output_size 0",)),
    Case("huge-input-size", BENCH + ["--model", "huge.onnx"], 2, ("input_size 100000",)),
    Case("huge-heightmap", ["compare", "huge-map.onnx", "huge-map.onnx"], 2, ("heightmap_size",)),
    Case("zero-std", ["calibrate", "zero-std.onnx", "-o", "q.onnx"], 2, ("color_std",)),
    Case("info-is-a-list", BENCH + ["--model", "info-list.onnx"], 2, ("edgeq.info", "list")),
    # graphs that do not match their spec are refused at load
    Case("add-graph-auto", ["evaluate", "add.onnx", "--random", "1", "-b", "auto"], 2, ("does not match its spec",)),
    Case("add-graph-openvino", BENCH[:2] + ["openvino"] + BENCH[3:] + ["--model", "add.onnx"], 2, ("does not match its spec",)),
    Case("add-graph-two-inputs", ["evaluate", "add2.onnx", "--random", "1"], 2, ("2 input(s)",)),
    Case("add-graph-calibrate", ["calibrate", "add.onnx", "-o", "q.onnx"], 2, ("does not match its spec",)),
    Case("spec-160-on-80", ["compare", "claims-80.onnx", "claims-80.onnx"], 2, ("does not match its spec", "input_size 80")),
    Case("dynamic-dims-probe", BENCH + ["--model", "dyn-claims-80.onnx"], 2, ("probe run",)),
    Case("dynamic-dims-calibrate", ["calibrate", "dyn-claims-80.onnx", "-o", "q.onnx"], 2, ("probe run",)),
    # corrupt files: one line each, whatever torch's unpickler raised
    *[Case(f"checkpoint-{n}", ["export", n, "-o", "x.onnx"], 2, (f"'{n}'",))
      for n in ("random.pt", "truncated.pt", "flipped0.pt", "flipped1.pt", "flipped2.pt",
                "pickle0.pt", "pickle1.pt", "pickle2.pt", "pickle3.pt", "pickle4.pt", "pickle5.pt")],
    Case("checkpoint-tampered", ["export", "tampered.pt", "-o", "x.onnx"], 2, ("is corrupted",)),
    Case("onnx-flipped-byte", BENCH + ["--model", "sealed-flipped.onnx"], 2, ("is corrupted",)),
    Case("spec-vs-arch", ["export", "spec-vs-arch.pt", "-o", "x.onnx"], 2, ("does not match architecture", "input_size 160")),
    Case("onnx-as-checkpoint", ["export", "m.onnx", "-o", "x.onnx"], 2, ("not a readable checkpoint",)),
    # numbers out of range, before any work
    Case("calibrate-negative-seed", ["calibrate", "m.onnx", "-o", "q.onnx", "--seed", "-1"], 2, ("--seed -1",)),
    Case("bench-negative-seed", BENCH + ["--model", "m.onnx", "--seed", "-1"], 2, ("--seed -1",)),
    Case("compare-negative-seed", ["compare", "m.onnx", "m.int8.onnx", "--seed", "-1"], 2, ("--seed -1",)),
    Case("init-negative-seed", ["init", "-o", "n.pt", "--seed", "-1"], 2, ("--seed -1",)),
    Case("seed-too-big", ["init", "-o", "n.pt", "--seed", str(2**40)], 2, ("--seed",)),
    Case("opset-99", ["export", "c.pt", "-o", "x.onnx", "--opset", "99"], 2, ("opset 99", "13 .. 20")),
    Case("opset-5", ["export", "c.pt", "-o", "x.onnx", "--opset", "5"], 2, ("opset 5",)),
    Case("images-huge-calibrate", ["calibrate", "m.onnx", "-o", "q.onnx", "--images", "100000000000"], 2, ("--images",)),
    Case("images-huge-compare", ["compare", "m.onnx", "m.int8.onnx", "--images", "100000000000"], 2, ("--images",)),
    Case("bench-zero-steps", BENCH[:-4] + ["--steps", "0", "--model", "m.onnx"], 2, ("--steps 0",)),
    Case("evaluate-zero-runs", ["evaluate", "m.onnx", "--runs", "0"], 2, ("runs must be an integer >= 1",)),
    Case("synth-zero", ["data", "synth", "-n", "0", "-o", "synth"], 2, ("-n 0",)),
    # valid input still works, and writes only what it was asked to
    Case("bench-valid", BENCH + ["--model", "m.onnx", "--json", "out/b.json"], 0, (), ("out/b.json", "out")),
    Case("bench-sealed", BENCH + ["--model", "sealed.onnx"], 0),
    Case("info-checkpoint", ["info", "c.pt"], 0),
]
if not ROOT:  # root writes in a chmod-555 folder anyway; the guard agrees with the kernel
    CLI_CASES.append(Case("read-only-folder", ["compare", "m.onnx", "m.int8.onnx", "--json", "ro/r.json"], 2, ("cannot write",)))


@pytest.mark.parametrize("case", CLI_CASES, ids=[c.id for c in CLI_CASES])
def test_cli_corpus(case: Case, corpus: Path, run_cli, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(corpus)  # the cwd is the corpus: scratch files dropped there are caught
    if case.id == "read-only-folder":
        (corpus / "ro").mkdir(exist_ok=True)
        (corpus / "ro").chmod(0o555)
    before = _hashes(corpus)
    code, out, err = run_cli(case.run)
    after = _hashes(corpus)
    assert code == case.code, (code, err[-500:])
    if case.code == 2:
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), err[-800:]
        for w in case.words:
            assert w in lines[0], (w, lines[0])
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed <= set(case.creates), f"files changed or left behind: {sorted(changed)}"
    for k in case.creates:
        target = corpus / k
        if target.is_file():
            target.unlink()
        elif target.is_dir():
            shutil.rmtree(target)


# -- the Python API ----------------------------------------------------------------------------
def _scene() -> Tuple[np.ndarray, np.ndarray]:
    z = np.load(FIXTURES / "scenes.npz")
    return z["color"][0], z["depth"][0]


def _rt(d: Path, **kw: Any) -> Any:
    from edgeq.runtime.runtime import Runtime

    return Runtime(d / "m.onnx", backend="ort-fp32", **kw)


def _closed_step(d: Path) -> Any:
    rt = _rt(d)
    rt.close()
    return rt.step(*_scene())


def _camera(d: Path, k: Any, pose: Any = None) -> Any:
    rt = _rt(d)
    color = np.zeros((48, 64, 3), np.uint8)
    depth = np.full((48, 64), 0.5, np.float32)
    return rt.step_camera(color, depth, np.asarray(k, dtype=float), np.eye(4) if pose is None else pose)


def _deep(d: Path, value: float) -> Any:
    color, depth = _scene()
    depth = depth.copy()
    depth[10, 10] = value
    return _rt(d).step(color, depth)


def _spec(**kw: Any) -> Any:
    from edgeq.runtime.spec import ModelSpec

    return ModelSpec(**kw)


def _runtime(path: Any, **kw: Any) -> Callable[[Path], Any]:
    def call(d: Path) -> Any:
        from edgeq.runtime.runtime import Runtime

        return Runtime(d / path if isinstance(path, str) else path, **kw)

    return call


K_OK = [[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]]
API_CASES = [
    Case("runtime-int-path", _runtime(123), 2, ("model_path", "int")),
    Case("runtime-none-path", _runtime(None), 2, ("model_path", "NoneType")),
    Case("stats-window-negative", lambda d: _rt(d, stats_window=-1), 2, ("stats_window -1",)),
    Case("stats-window-string", lambda d: _rt(d, stats_window="big"), 2, ("stats_window 'big'",)),
    Case("stats-window-zero", lambda d: _rt(d, stats_window=0), 2, ("stats_window 0",)),
    Case("threads-negative", lambda d: _rt(d, threads=-1), 2, ("threads -1",)),
    Case("unknown-option", lambda d: _rt(d, devcie="cpu"), 2, ("unknown option", "devcie", "cpu_only")),
    Case("step-after-close", _closed_step, 2, ("closed",)),
    Case("nan-intrinsics", lambda d: _camera(d, [[math.nan, 0, 32], [0, 500, 24], [0, 0, 1]]), 2, ("intrinsics",)),
    Case("zero-intrinsics", lambda d: _camera(d, np.zeros((3, 3))), 2, ("intrinsics", "fx, fy > 0")),
    Case("nan-pose", lambda d: _camera(d, K_OK, np.full((4, 4), math.nan)), 2, ("camera_pose",)),
    Case("non-rigid-pose", lambda d: _camera(d, K_OK, np.diag([2.0, 2.0, 2.0, 1.0])), 2, ("rigid",)),
    Case("depth-1e30", lambda d: _deep(d, 1e30), 2, ("depth max", "metres")),
    Case("depth-in-mm", lambda d: _deep(d, 120.0), 2, ("depth max",)),
    Case("previous-not-action", lambda d: _rt(d).step(*_scene(), previous="x"), 2, ("previous",)),
    Case("ort-int8-hint", _runtime("m.onnx", backend="ort-int8"), 2, ("edgeq calibrate",)),
    Case("openvino-add-graph", _runtime("add.onnx", backend="openvino"), 2, ("does not match its spec",)),
    Case("runtime-nan-spec", _runtime("nan.onnx"), 2, ("resolution nan",)),
    Case("runtime-dynamic-probe", _runtime("dyn-claims-80.onnx", backend="ort-fp32"), 2, ("probe run",)),
    Case("runtime-flipped", _runtime("sealed-flipped.onnx", backend="ort-fp32"), 2, ("is corrupted",)),
    Case("spec-nan-resolution", lambda d: _spec(resolution=math.nan), 2, ("resolution nan",)),
    Case("spec-all-problems", lambda d: _spec(input_size=0, num_rotations=2.5, depth_std=-1), 2,
         ("input_size 0", "num_rotations 2.5", "depth_std -1")),
    Case("spec-bool-size", lambda d: _spec(input_size=True), 2, ("input_size True",)),
    Case("spec-inf-workspace", lambda d: _spec(workspace=((0, math.inf), (0, 1), (0, 1))), 2, ("workspace",)),
    Case("spec-output-over-input", lambda d: _spec(input_size=16, output_size=20), 2, ("output_size 20", "at most")),
    Case("export-opset-99", lambda d: __import__("edgeq.export", fromlist=["x"]).export_onnx(d / "c.pt", d / "x.onnx", opset=99), 2, ("opset 99",)),
    Case("load-random-pt", lambda d: __import__("edgeq.models.checkpoint", fromlist=["x"]).load(d / "random.pt"), 2, ("checkpoint",)),
    # valid calls work
    Case("runtime-valid-step", lambda d: _rt(d, stats_window=1).step(*_scene()), 0),
    Case("runtime-sealed", _runtime("sealed.onnx", backend="ort-fp32"), 0),
    Case("camera-valid", lambda d: _camera(d, K_OK), 0),
]


@pytest.mark.parametrize("case", API_CASES, ids=[c.id for c in API_CASES])
def test_api_corpus(case: Case, corpus: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(corpus)
    before = _hashes(corpus)
    if case.code == 2:
        with pytest.raises(EdgeqError) as info:
            case.run(corpus)
        msg = str(info.value)
        assert "\n" not in msg, msg
        for w in case.words:
            assert w in msg, (w, msg)
    else:
        case.run(corpus)
    assert _hashes(corpus) == before


def test_onnx_digest_verified_and_absent_noted(corpus: Path, caplog: pytest.LogCaptureFixture) -> None:
    import onnx

    from edgeq.runtime import digest
    from edgeq.runtime.onnx_meta import read_metadata_map

    assert digest.verify(corpus / "sealed.onnx", read_metadata_map(corpus / "sealed.onnx")) is True
    proto = onnx.load(str(corpus / "m.int8.onnx"))  # a file from before digests: drop the key
    kept = [(e.key, e.value) for e in proto.metadata_props if e.key != digest.GRAPH_DIGEST_KEY]
    del proto.metadata_props[:]
    for k, v in kept:
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    unsealed = corpus.parent / "unsealed.onnx"  # outside the corpus folder, whose hashes other tests check
    onnx.save(proto, str(unsealed))
    with caplog.at_level("WARNING", logger="edgeq"):
        assert digest.verify(unsealed, read_metadata_map(unsealed)) is False
    assert "carries no weight digest" in caplog.text


def test_checkpoint_digest(corpus: Path, caplog: pytest.LogCaptureFixture) -> None:
    import torch

    from edgeq.models.checkpoint import DIGEST_KEY, load

    assert load(corpus / "c.pt").verified
    assert load(Path(__file__).parents[1] / "edgeq" / "zoo" / "fcn-160-4l.pt").verified  # shipped with one
    payload = torch.load(str(corpus / "c.pt"), weights_only=True)
    del payload[DIGEST_KEY]  # a checkpoint from before digests
    old = corpus.parent / "old.pt"  # outside the corpus folder, whose hashes other tests check
    torch.save(payload, str(old))
    with caplog.at_level("WARNING", logger="edgeq"):
        assert not load(old).verified
    assert "carries no weight digest" in caplog.text


# -- leftovers of dead runs are swept; write errors are one line ----------------------------------
def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temp_files_and_run_folders_are_swept(tmp_path: Path) -> None:
    from edgeq import fileio

    dead = _dead_pid()
    stale = tmp_path / f".a.onnx.{dead}-0123abcd.edgeq.tmp"
    live = tmp_path / f".a.onnx.{os.getpid()}-0123abcd.edgeq.tmp"
    other = tmp_path / ".a.onnx.zz.tmp"  # not edgeq's pattern: never touched
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    fileio.atomic_write_text(tmp_path / "b.json", "{}")
    assert not stale.exists() and live.exists() and other.exists()
    assert (tmp_path / "b.json").read_text() == "{}"
    run = tmp_path / f"edgeq-run-{dead}-89abcdef"
    (run / "edgeq-calib-x").mkdir(parents=True)
    assert fileio.sweep_stale_runs(tmp_path) == [run] and not run.exists()


def test_write_errors_are_one_line(tmp_path: Path) -> None:
    from edgeq import fileio

    (tmp_path / "f").write_text("a file")
    for dest in (tmp_path / "f" / "x.json", Path("/proc/edgeq-x.json")):
        with pytest.raises(fileio.WriteError, match="cannot write") as info:
            fileio.atomic_write_text(dest, "{}")
        assert "\n" not in str(info.value) and isinstance(info.value, OSError)
    with pytest.raises(ZeroDivisionError):  # the writer's own failure passes through, temp file gone
        with fileio.atomic_path(tmp_path / "g.json") as tmp:
            tmp.write_text("half")
            raise ZeroDivisionError("the writer failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
