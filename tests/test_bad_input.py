"""The bad-input corpus: every case is a row of one table, run in-process.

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
import time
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
        graph = helper.make_graph(
            [helper.make_node("Add", ["heightmaps", "one"], ["q"])], "add", [x], [y], [one]
        )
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
    torch.save(
        {"format": "edgeq-checkpoint", "version": 1, "arch": "fcn-80-3l", "spec": {"x": [1, 2, 3]}}, small
    )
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
    _hostile_files(m, d)
    return d


def _laughs(levels: int = 9) -> str:
    """A YAML 'billion laughs': 9 levels of 9 aliases each, 9**9 strings once expanded, 400 bytes."""
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    prev = "a"
    for n in "bcdefghijk"[: levels - 1]:
        lines.append(f"{n}: &{n} [" + ",".join([f"*{prev}"] * 9) + "]")
        prev = n
    return "\n".join(lines) + f"\nexport: *{prev}\n"


def _meta(src: Path, dest: Path, key: str, value: str) -> Path:
    proto = onnx.load(str(src))
    for e in proto.metadata_props:
        if e.key == key:
            e.value = value
    onnx.save(proto, str(dest))
    return dest


def _hostile_files(m: Path, d: Path) -> None:
    """Parsers' and numbers' corpus: recipes, metadata, sidecars, external data, heightmaps."""
    from edgeq.runtime import digest

    os.mkfifo(d / "fifo.onnx")  # a model path that is not a regular file: said as what it is
    (d / "folder.onnx").mkdir()
    (d / "laughs.yaml").write_text(_laughs())
    (d / "laughs6.yaml").write_text(_laughs(6))
    (d / "deep-flow.yaml").write_text("export: " + "[" * 300 + "]" * 300 + "\n")
    (d / "deep-block.yaml").write_text("export:\n" + "".join("  " * i + f"k{i}:\n" for i in range(1, 60)))
    (d / "self.yaml").write_text("export: &a [*a]\n")
    (d / "binary.yaml").write_bytes(b"export: \xff\xfe\x00\n")
    (d / "big.yaml").write_text("model: m.onnx\n# " + "x" * (2 << 20) + "\n")
    recipes = {
        "summary-is-export": "model: c.pt\nsummary: out.onnx\nexport: {output: out.onnx}\n",
        "bench-json-is-export": "model: c.pt\nexport: {output: out.onnx}\nbench: {backend: ort-fp32, "
        "json: out.onnx}\n",
        "evaluate-json-is-calibrate": "model: m.onnx\ncalibrate: {output: q.onnx}\nevaluate: "
        "{json: q.onnx}\n",
        "summary-is-link": "model: m.onnx\nsummary: link.json\nbench: {backend: ort-fp32}\n",
        "summary-is-hardlink": "model: m.onnx\nsummary: hard.json\nbench: {backend: ort-fp32}\n",
        "plot-is-calibrate-default": "model: m.onnx\ncalibrate: {}\nbench: {backend: ort-fp32, plot: "
        "m.int8.onnx}\n",
        "export-default-is-summary": "model: c.pt\nsummary: export/c.onnx\nexport: {}\n",
        "summary-not-json": "model: m.onnx\nsummary: s.txt\nbench: {backend: ort-fp32}\n",
    }
    for name, text in recipes.items():
        (d / f"r-{name}.yaml").write_text(text)
    # JSON in ONNX metadata: nesting, size, encoding
    _meta(m, d / "deep-info.onnx", "edgeq.info", "[" * 100000 + "]" * 100000)
    _meta(m, d / "deep-spec.onnx", "edgeq.spec", '{"a":' * 5000 + "1" + "}" * 5000)
    _meta(m, d / "huge-info.onnx", "edgeq.info", '{"pad": "' + "x" * (3 << 20) + '"}')
    proto = onnx.load(str(m))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            e.value = "@@@@INFO@@@@"
    raw = proto.SerializeToString().replace(b"@@@@INFO@@@@", b"\xff\xfe" * 6)
    (d / "latin.onnx").write_bytes(raw)
    # weights in external data, sealed over graph + data; then scaled x50 (and moved out of the folder)
    ext = d / "ext"
    ext.mkdir()
    onnx.save_model(
        onnx.load(str(m)),
        str(ext / "e.onnx"),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="e.data",
        size_threshold=0,
    )
    sealed = onnx.load(str(ext / "e.onnx"), load_external_data=False)
    digest.seal(sealed, ext)
    onnx.save(sealed, str(ext / "e.onnx"))
    scaled = d / "ext-scaled"
    scaled.mkdir()
    shutil.copy(ext / "e.onnx", scaled / "e.onnx")
    (scaled / "e.data").write_bytes((np.frombuffer((ext / "e.data").read_bytes(), np.float32) * 50).tobytes())
    graph_only = d / "ext-graph-sealed"  # digest over the graph bytes only (older files), weights then scaled
    graph_only.mkdir()
    p = onnx.load(str(ext / "e.onnx"), load_external_data=False)
    for e in p.metadata_props:
        if e.key == digest.GRAPH_DIGEST_KEY:
            import hashlib

            e.value = hashlib.sha256(digest.graph_bytes(p.SerializeToString())).hexdigest()
    onnx.save(p, str(graph_only / "e.onnx"))
    shutil.copy(scaled / "e.data", graph_only / "e.data")
    escape = d / "ext-escape"
    escape.mkdir()
    p = onnx.load(str(ext / "e.onnx"), load_external_data=False)
    for t in p.graph.initializer:
        for kv in t.external_data:
            if kv.key == "location":
                kv.value = "../ext/e.data"
    onnx.save(p, str(escape / "e.onnx"))
    # engine sidecars: nesting, size, encoding (no TensorRT needed to read them)
    for name, data in (
        ("deep", b"[" * 100000 + b"]" * 100000),
        ("huge", b'{"x": "' + b"y" * (3 << 20) + b'"}'),
        ("latin", b'{"format": "\xff\xfe"}'),
    ):
        (d / f"{name}.engine").write_bytes(b"engine")
        (d / f"{name}.engine.json").write_bytes(data)
    # heightmaps the runtime refuses: millimetres, the wrong size; a corrupt policy-state file
    color = np.zeros((224, 224, 3), np.uint8)
    for name, depth in (
        ("mm", np.full((224, 224), 120.0, np.float32)),
        ("small", np.zeros((100, 100), np.float32)),
    ):
        (d / f"hm-{name}").mkdir()
        for i in range(3):
            np.savez(
                d / f"hm-{name}" / f"{i}.npz", color=color[: depth.shape[0], : depth.shape[1]], depth=depth
            )
    (d / "states-broken.npz").write_bytes(b"PK\x03\x04 not really a zip")
    np.savez(
        d / "states-mm.npz",
        colors=np.zeros((4, 224, 224, 3), np.uint8),
        depths=np.full((4, 224, 224), 55.0, np.float32),
        meta=np.asarray(json.dumps({"model": "m.onnx", "seed": 0, "count": 4, "scenes": "random"})),
    )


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
    Case("bench-json-is-model", BENCH + ["m.onnx", "--json", "m.onnx"], 2, ("--json", "is the input")),
    Case("bench-plot-is-model", BENCH + ["m.onnx", "--plot", "m.onnx"], 2, ("--plot", "is the input")),
    Case("compare-json-is-a", ["compare", "m.onnx", "m.int8.onnx", "--json", "m.onnx"], 2, ("is the input",)),
    Case("evaluate-json-is-model", ["evaluate", "m.onnx", "--json", "m.onnx"], 2, ("is the input",)),
    Case("export-over-its-checkpoint", ["export", "c.onnx", "-o", "c.onnx"], 2, ("is the input", "c.onnx")),
    Case("calibrate-over-its-model", ["calibrate", "m.onnx", "-o", "m.onnx"], 2, ("is the input",)),
    # ... nor through a symlink or a hard link
    Case(
        "json-symlink-to-model",
        ["compare", "m.onnx", "m.int8.onnx", "--json", "link.json"],
        2,
        ("is the input",),
    ),
    Case(
        "json-hardlink-to-model",
        ["compare", "m.onnx", "m.int8.onnx", "--json", "hard.json"],
        2,
        ("is the input",),
    ),
    Case("bench-json-symlink", BENCH + ["m.onnx", "--json", "link.json"], 2, ("is the input",)),
    Case(
        "two-outputs-one-file", BENCH + ["m.onnx", "--json", "x.json", "--plot", "x.json"], 2, ("same file",)
    ),
    # suffixes
    Case("init-over-onnx", ["init", "-o", "m.onnx"], 2, ("-o", "must end in .pt")),
    Case("bench-plot-not-png", BENCH + ["m.onnx", "--plot", "p.jpg"], 2, ("must end in .png",)),
    Case(
        "compare-json-not-json",
        ["compare", "m.onnx", "m.int8.onnx", "--json", "r.txt"],
        2,
        ("must end in .json",),
    ),
    Case("export-not-onnx", ["export", "c.pt", "-o", "x.pt"], 2, ("must end in .onnx",)),
    Case("calibrate-not-onnx", ["calibrate", "m.onnx", "-o", "q.engine"], 2, ("must end in .onnx",)),
    Case("train-plot-not-png", ["train-plot", ".", "-o", "m.onnx"], 2, ("must end in .png",)),
    Case("build-engine-not-engine", ["build-engine", "m.onnx", "-o", "e.onnx"], 2, ("must end in .engine",)),
    Case("qat-not-onnx", ["qat", "c.pt", "-o", "q.pt"], 2, ("must end in .onnx",)),
    # output paths the OS refuses: all before any work
    Case(
        "output-under-a-file",
        ["compare", "m.onnx", "m.int8.onnx", "--json", "m.onnx/r.json"],
        2,
        ("which is a file",),
    ),
    Case(
        "output-is-a-folder", ["compare", "m.onnx", "m.int8.onnx", "--json", "dir.json"], 2, ("is a folder",)
    ),
    Case(
        "output-in-proc",
        BENCH + ["m.onnx", "--json", "/proc/edgeq.json"],
        2,
        ("cannot write in folder", "/proc"),
    ),
    Case("export-in-proc", ["export", "c.pt", "-o", "/proc/x.onnx"], 2, ("cannot write in folder",)),
    Case("folder-output-is-file", ["data", "synth", "--images", "1", "-o", "m.onnx"], 2, ("is a file",)),
    Case("bench-cache-is-file", BENCH + ["m.onnx", "--cache", "m.int8.onnx"], 2, ("--cache", "is a file")),
    # specs of the wrong type or range: the field and what is accepted
    Case("nan-resolution-bench", BENCH + ["nan.onnx"], 2, ("resolution nan", "> 0")),
    Case("nan-resolution-evaluate", ["evaluate", "nan.onnx", "--random", "1"], 2, ("resolution nan",)),
    Case("nan-resolution-calibrate", ["calibrate", "nan.onnx", "-o", "q.onnx"], 2, ("resolution nan",)),
    Case("float-size", BENCH + ["float-size.onnx"], 2, ("input_size 160.0", "whole number")),
    Case("string-size", BENCH + ["str-size.onnx"], 2, ("input_size '160'", "whole number")),
    Case("string-workspace", BENCH + ["str-workspace.onnx"], 2, ("workspace", "3 pairs")),
    Case("short-color-mean", BENCH + ["short-mean.onnx"], 2, ("color_mean [0.5]", "3 finite")),
    Case("zero-output-size", BENCH + ["zero-out.onnx"], 2, ("output_size 0",)),
    Case("huge-input-size", BENCH + ["huge.onnx"], 2, ("input_size 100000",)),
    Case("huge-heightmap", ["compare", "huge-map.onnx", "huge-map.onnx"], 2, ("heightmap_size",)),
    Case("zero-std", ["calibrate", "zero-std.onnx", "-o", "q.onnx"], 2, ("color_std",)),
    Case("info-is-a-list", BENCH + ["info-list.onnx"], 2, ("edgeq.info", "list")),
    # graphs that do not match their spec are refused at load
    Case(
        "add-graph-auto",
        ["evaluate", "add.onnx", "--random", "1", "-b", "auto"],
        2,
        ("does not match its spec",),
    ),
    Case(
        "add-graph-openvino",
        BENCH[:2] + ["openvino"] + BENCH[3:] + ["add.onnx"],
        2,
        ("does not match its spec",),
    ),
    Case("add-graph-two-inputs", ["evaluate", "add2.onnx", "--random", "1"], 2, ("2 input(s)",)),
    Case("add-graph-calibrate", ["calibrate", "add.onnx", "-o", "q.onnx"], 2, ("does not match its spec",)),
    Case(
        "spec-160-on-80",
        ["compare", "claims-80.onnx", "claims-80.onnx"],
        2,
        ("does not match its spec", "input_size 80"),
    ),
    Case("dynamic-dims-probe", BENCH + ["dyn-claims-80.onnx"], 2, ("probe run",)),
    Case("dynamic-dims-calibrate", ["calibrate", "dyn-claims-80.onnx", "-o", "q.onnx"], 2, ("probe run",)),
    # corrupt files: one line each, whatever torch's unpickler raised
    *[
        Case(f"checkpoint-{n}", ["export", n, "-o", "x.onnx"], 2, (f"'{n}'",))
        for n in (
            "random.pt",
            "truncated.pt",
            "flipped0.pt",
            "flipped1.pt",
            "flipped2.pt",
            "pickle0.pt",
            "pickle1.pt",
            "pickle2.pt",
            "pickle3.pt",
            "pickle4.pt",
            "pickle5.pt",
        )
    ],
    Case("checkpoint-tampered", ["export", "tampered.pt", "-o", "x.onnx"], 2, ("is corrupted",)),
    Case("onnx-flipped-byte", BENCH + ["sealed-flipped.onnx"], 2, ("is corrupted",)),
    Case(
        "spec-vs-arch",
        ["export", "spec-vs-arch.pt", "-o", "x.onnx"],
        2,
        ("does not match architecture", "input_size 160"),
    ),
    Case("onnx-as-checkpoint", ["export", "m.onnx", "-o", "x.onnx"], 2, ("not a readable checkpoint",)),
    # numbers out of range, before any work
    Case(
        "calibrate-negative-seed", ["calibrate", "m.onnx", "-o", "q.onnx", "--seed", "-1"], 2, ("--seed -1",)
    ),
    Case("bench-negative-seed", BENCH + ["m.onnx", "--seed", "-1"], 2, ("--seed -1",)),
    Case("compare-negative-seed", ["compare", "m.onnx", "m.int8.onnx", "--seed", "-1"], 2, ("--seed -1",)),
    Case("init-negative-seed", ["init", "-o", "n.pt", "--seed", "-1"], 2, ("--seed -1",)),
    Case("seed-too-big", ["init", "-o", "n.pt", "--seed", str(2**40)], 2, ("--seed",)),
    Case("opset-99", ["export", "c.pt", "-o", "x.onnx", "--opset", "99"], 2, ("opset 99", "13 .. 20")),
    Case("opset-5", ["export", "c.pt", "-o", "x.onnx", "--opset", "5"], 2, ("opset 5",)),
    Case(
        "images-huge-calibrate",
        ["calibrate", "m.onnx", "-o", "q.onnx", "--images", "100000000000"],
        2,
        ("--images",),
    ),
    Case(
        "images-huge-compare",
        ["compare", "m.onnx", "m.int8.onnx", "--images", "100000000000"],
        2,
        ("--images",),
    ),
    Case("bench-zero-steps", BENCH[:-4] + ["--steps", "0", "m.onnx"], 2, ("--steps 0",)),
    Case("evaluate-zero-runs", ["evaluate", "m.onnx", "--runs", "0"], 2, ("runs must be an integer >= 1",)),
    Case("synth-zero", ["data", "synth", "--images", "0", "-o", "synth"], 2, ("--images 0",)),
    # -- bounds on every number, before any work ----------------------------------------------
    Case(
        "bench-threads-huge",
        ["bench", "m.onnx"] + BENCH[1:] + ["--threads", "100000"],
        2,
        ("threads 100000", "1 .. 256"),
    ),
    Case("bench-threads-257", ["bench", "m.onnx"] + BENCH[1:] + ["--threads", "257"], 2, ("threads 257",)),
    Case("evaluate-runs-huge", ["evaluate", "m.onnx", "--runs", "1000000000"], 2, ("runs", "<= 10,000")),
    Case(
        "evaluate-random-huge", ["evaluate", "m.onnx", "--random", "1000000000"], 2, ("random", "<= 100,000")
    ),
    Case(
        "evaluate-max-actions-huge",
        ["evaluate", "m.onnx", "--random", "1", "--max-actions", "1000000000"],
        2,
        ("max_actions",),
    ),
    # -- parsers: YAML recipes (alias expansion, nesting, size, encoding) ------------------------
    Case("recipe-billion-laughs", ["run", "laughs.yaml"], 2, ("laughs.yaml", "100,000 values")),
    Case("recipe-laughs-6", ["run", "laughs6.yaml"], 2, ("laughs6.yaml", "100,000 values")),
    Case("recipe-deep-flow", ["run", "deep-flow.yaml"], 2, ("deep-flow.yaml", "32")),
    Case("recipe-deep-block", ["run", "deep-block.yaml"], 2, ("deep-block.yaml", "32 levels")),
    Case("recipe-recursive-alias", ["run", "self.yaml"], 2, ("self.yaml", "recursive alias")),
    Case("recipe-binary", ["run", "binary.yaml"], 2, ("binary.yaml", "not a text file")),
    Case("recipe-too-big", ["run", "big.yaml"], 2, ("big.yaml", "at most 1,048,576")),
    # -- parsers: JSON in ONNX metadata and in engine sidecars -----------------------------------
    Case(
        "metadata-deep-info",
        ["bench", "deep-info.onnx"] + BENCH[1:],
        2,
        ("deep-info.onnx", "edgeq.info", "deeper than 32"),
    ),
    Case(
        "metadata-deep-spec",
        ["compare", "deep-spec.onnx", "m.onnx"],
        2,
        ("deep-spec.onnx", "edgeq.spec", "deeper than 32"),
    ),
    Case(
        "metadata-huge-info",
        ["bench", "huge-info.onnx"] + BENCH[1:],
        2,
        ("huge-info.onnx", "at most 1,048,576"),
    ),
    Case("metadata-not-utf8", ["bench", "latin.onnx"] + BENCH[1:], 2, ("latin.onnx", "not UTF-8")),
    Case(
        "metadata-not-utf8-calibrate",
        ["calibrate", "latin.onnx", "-o", "q.onnx"],
        2,
        ("latin.onnx", "not UTF-8"),
    ),
    # -- recipes use the commands' output guard, for the whole recipe, before the first stage ----
    Case(
        "recipe-summary-is-export",
        ["run", "r-summary-is-export.yaml"],
        2,
        ("'summary'", "'export.output'", "same file"),
    ),
    Case(
        "recipe-bench-json-is-export",
        ["run", "r-bench-json-is-export.yaml"],
        2,
        ("'bench.json'", "'export.output'", "same file"),
    ),
    Case(
        "recipe-evaluate-json-is-calibrate",
        ["run", "r-evaluate-json-is-calibrate.yaml"],
        2,
        ("'evaluate.json'", "same file"),
    ),
    Case(
        "recipe-summary-is-link",
        ["run", "r-summary-is-link.yaml"],
        2,
        ("'summary'", "would write over", "m.onnx"),
    ),
    Case(
        "recipe-summary-is-hardlink",
        ["run", "r-summary-is-hardlink.yaml"],
        2,
        ("'summary'", "would write over", "m.onnx"),
    ),
    Case(
        "recipe-plot-is-calibrate-default",
        ["run", "r-plot-is-calibrate-default.yaml"],
        2,
        ("'bench.plot'", "'calibrate.output'"),
    ),
    Case(
        "recipe-export-default-is-summary",
        ["run", "r-export-default-is-summary.yaml"],
        2,
        ("'export.output'", "'summary'", "same file"),
    ),
    Case(
        "recipe-summary-not-json", ["run", "r-summary-not-json.yaml"], 2, ("'summary'", "must end in .json")
    ),
    # -- weights verified wherever they live ------------------------------------------------------
    Case("external-data-scaled", ["bench", "ext-scaled/e.onnx"] + BENCH[1:], 2, ("e.onnx", "is corrupted")),
    Case(
        "external-data-graph-only-digest",
        ["bench", "ext-graph-sealed/e.onnx"] + BENCH[1:],
        2,
        ("is corrupted",),
    ),
    Case("external-data-outside-folder", ["bench", "ext-escape/e.onnx"] + BENCH[1:], 2, ("e.onnx",)),
    # -- calibration data checked like run-time data, before any work ----------------------------
    Case(
        "calibrate-mm-heightmaps",
        ["calibrate", "m.onnx", "-o", "q.onnx", "--data", "hm-mm", "--images", "2", "--heldout", "1"],
        2,
        ("depth max 120", "metres, not millimetres"),
    ),
    Case(
        "compare-mm-heightmaps",
        ["compare", "m.onnx", "m.int8.onnx", "--data", "hm-mm", "--images", "2"],
        2,
        ("depth max 120",),
    ),
    Case(
        "calibrate-small-heightmaps",
        ["calibrate", "m.onnx", "-o", "q.onnx", "--data", "hm-small", "--images", "2", "--heldout", "1"],
        2,
        ("100x100", "224x224"),
    ),
    Case(
        "compare-small-heightmaps",
        ["compare", "m.onnx", "m.int8.onnx", "--data", "hm-small", "--images", "2"],
        2,
        ("100x100",),
    ),
    Case(
        "calibrate-broken-states",
        ["calibrate", "m.onnx", "-o", "q.onnx", "--data", "states-broken.npz", "--images", "2"],
        2,
        ("states-broken.npz", "not readable"),
    ),
    Case(
        "compare-mm-states",
        ["compare", "m.onnx", "m.int8.onnx", "--data", "states-mm.npz", "--images", "2"],
        2,
        ("depth max 55",),
    ),
    Case("external-data-valid", ["bench", "ext/e.onnx"] + BENCH[1:], 0),
    # valid input still works, and writes only what it was asked to
    Case("bench-valid", BENCH + ["m.onnx", "--json", "out/b.json"], 0, (), ("out/b.json", "out")),
    Case("bench-sealed", BENCH + ["sealed.onnx"], 0),
    Case("info-checkpoint", ["info", "c.pt"], 0),
]
if not ROOT:  # root writes in a chmod-555 folder anyway; the guard agrees with the kernel
    CLI_CASES.append(
        Case(
            "read-only-folder",
            ["compare", "m.onnx", "m.int8.onnx", "--json", "ro/r.json"],
            2,
            ("cannot write",),
        )
    )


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


#: a camera 0.5 m above the table at (x, y) = (-0.5, 0), looking down (rotation diag(1, -1, -1)):
#: with K_OK its 64 x 48 pixels see 6.4 x 4.8 cm of the table, 32 x 24 = 768 of the 224 x 224 cells
DOWN = np.array([[1.0, 0, 0, -0.5], [0, -1.0, 0, 0], [0, 0, -1.0, 0.5], [0, 0, 0, 1]])


def _camera(d: Path, k: Any, pose: Any = None, depth: Any = None, **kw: Any) -> Any:
    rt = _rt(d)
    color = np.zeros((48, 64, 3), np.uint8)
    depth = np.full((48, 64), 0.5, np.float32) if depth is None else depth
    return rt.step_camera(color, depth, np.asarray(k, dtype=float), DOWN if pose is None else pose, **kw)


def _deep(d: Path, value: float) -> Any:
    color, depth = _scene()
    depth = depth.copy()
    depth[10, 10] = value
    return _rt(d).step(color, depth)


def _frame() -> Tuple[np.ndarray, np.ndarray]:
    return np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 0.5, np.float32)


def _evaluate(d: Path, **kw: Any) -> Any:
    from edgeq.sim.eval_options import EvalOptions
    from edgeq.sim.evaluate import evaluate

    return evaluate(str(d / "m.onnx"), EvalOptions(backend="ort-fp32", **kw), progress=False)


def _sidecar(d: Path, name: str) -> Any:
    from edgeq.runtime.trt.engine_info import read_engine_info

    return read_engine_info(d / f"{name}.engine")


def _states(path: Path) -> Any:
    from edgeq.data.policy_states import load_cache

    return load_cache(path)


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
    Case(
        "nan-intrinsics",
        lambda d: _camera(d, [[math.nan, 0, 32], [0, 500, 24], [0, 0, 1]]),
        2,
        ("intrinsics",),
    ),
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
    Case(
        "spec-all-problems",
        lambda d: _spec(input_size=0, num_rotations=2.5, depth_std=-1),
        2,
        ("input_size 0", "num_rotations 2.5", "depth_std -1"),
    ),
    Case("spec-bool-size", lambda d: _spec(input_size=True), 2, ("input_size True",)),
    Case("spec-inf-workspace", lambda d: _spec(workspace=((0, math.inf), (0, 1), (0, 1))), 2, ("workspace",)),
    Case(
        "spec-output-over-input",
        lambda d: _spec(input_size=16, output_size=20),
        2,
        ("output_size 20", "at most"),
    ),
    Case(
        "export-opset-99",
        lambda d: __import__("edgeq.export", fromlist=["x"]).export_onnx(d / "c.pt", d / "x.onnx", opset=99),
        2,
        ("opset 99",),
    ),
    Case(
        "load-random-pt",
        lambda d: __import__("edgeq.models.checkpoint", fromlist=["x"]).load(d / "random.pt"),
        2,
        ("checkpoint",),
    ),
    # -- numbers, parsers, weights, camera frames ----------------------------------------------
    Case("threads-huge", lambda d: _rt(d, threads=100000), 2, ("threads 100000", "1 .. 256")),
    Case("threads-float", lambda d: _rt(d, threads=2.0), 2, ("threads 2.0",)),
    Case(
        "camera-nan-depth-scale",
        lambda d: _rt(d).step_camera(*_frame(), np.asarray(K_OK), np.eye(4), depth_scale=math.nan),
        2,
        ("depth_scale nan",),
    ),
    Case(
        "camera-zero-depth-scale",
        lambda d: _rt(d).step_camera(*_frame(), np.asarray(K_OK), np.eye(4), depth_scale=0.0),
        2,
        ("depth_scale 0.0",),
    ),
    Case(
        "camera-mm-without-scale",
        lambda d: _rt(d).step_camera(_frame()[0], _frame()[1] * 1000, np.asarray(K_OK), np.eye(4)),
        2,
        ("depth_scale 0.001",),
    ),
    Case("evaluate-runs-huge", lambda d: _evaluate(d, runs=10**9), 2, ("runs", "10,000")),
    Case("evaluate-nan-jitter", lambda d: _evaluate(d, jitter_m=math.nan), 2, ("jitter_m nan",)),
    Case("evaluate-seed-negative", lambda d: _evaluate(d, seed=-1), 2, ("seed -1",)),
    Case("runtime-deep-info", _runtime("deep-info.onnx", backend="ort-fp32"), 2, ("deeper than 32",)),
    Case("runtime-huge-info", _runtime("huge-info.onnx", backend="ort-fp32"), 2, ("at most 1,048,576",)),
    Case("runtime-latin-metadata", _runtime("latin.onnx", backend="ort-fp32"), 2, ("not UTF-8",)),
    Case("runtime-external-scaled", _runtime("ext-scaled/e.onnx", backend="ort-fp32"), 2, ("is corrupted",)),
    Case(
        "runtime-external-graph-only",
        _runtime("ext-graph-sealed/e.onnx", backend="ort-fp32"),
        2,
        ("is corrupted",),
    ),
    Case("sidecar-deep", lambda d: _sidecar(d, "deep"), 2, ("deep.engine.json", "deeper than 32")),
    Case("sidecar-huge", lambda d: _sidecar(d, "huge"), 2, ("huge.engine.json", "at most 1,048,576")),
    Case("sidecar-latin", lambda d: _sidecar(d, "latin"), 2, ("latin.engine.json", "not UTF-8")),
    Case(
        "states-broken", lambda d: _states(d / "states-broken.npz"), 2, ("states-broken.npz", "not readable")
    ),
    # valid calls work
    Case("runtime-external-valid", _runtime("ext/e.onnx", backend="ort-fp32"), 0),
    Case("runtime-valid-step", lambda d: _rt(d, stats_window=1).step(*_scene()), 0),
    Case("runtime-sealed", _runtime("sealed.onnx", backend="ort-fp32"), 0),
    Case("camera-valid", lambda d: _camera(d, K_OK), 0),
    Case("camera-valid-uint16-mm", lambda d: _camera(d, K_OK, depth=_mm(500), depth_scale=0.001), 0),
    # -- a decision on nothing; rotations, intrinsics, frame sizes ------------------------------
    Case("camera-all-nan", lambda d: _camera(d, K_OK, depth=np.full((48, 64), np.nan)), 2, ("0 of 3,072",)),
    Case("camera-all-inf", lambda d: _camera(d, K_OK, depth=np.full((48, 64), np.inf)), 2, ("0 of 3,072",)),
    Case(
        "camera-uint16-zero",
        lambda d: _camera(d, K_OK, depth=_mm(0), depth_scale=0.001),
        2,
        ("0 of 3,072 depth pixels have a reading",),
    ),
    Case("camera-negative", lambda d: _camera(d, K_OK, depth=np.full((48, 64), -0.5)), 2, ("0 of 3,072",)),
    Case("camera-far-pose", lambda d: _camera(d, K_OK, pose=_moved(DOWN, 1e30)), 2, ("0 fall inside",)),
    Case(
        "camera-huge-fx",
        lambda d: _camera(d, [[1e300, 0, 32], [0, 1e300, 24], [0, 0, 1]]),
        2,
        ("3,072 fall inside", "filling 1 of 50,176"),
    ),
    Case("camera-metres-as-mm", lambda d: _camera(d, K_OK, depth_scale=0.001), 2, ("0 fall inside",)),
    Case(
        "camera-mirror-pose",
        lambda d: _camera(d, K_OK, pose=DOWN @ np.diag([1.0, 1, -1, 1])),
        2,
        ("reflection",),
    ),
    Case("camera-skew", lambda d: _camera(d, [[500.0, 3, 32], [0, 500, 24], [0, 0, 1]]), 2, ("skew 3",)),
    Case(
        "camera-last-row", lambda d: _camera(d, [[500.0, 0, 32], [0, 500, 24], [0, 0, 2]]), 2, ("last row",)
    ),
    Case(
        "camera-huge-frame",
        lambda d: _camera(d, K_OK, depth=np.zeros((4097, 4097), np.uint16)),
        2,
        ("16,785,409 pixels", "16,777,216"),
    ),
    Case(
        "camera-masked-all",
        lambda d: _camera(d, K_OK, depth=np.ma.masked_all((48, 64), np.float32)),
        2,
        ("0 of 3,072",),
    ),
    Case("camera-float64-1e300", lambda d: _camera(d, K_OK, depth=np.full((48, 64), 1e300)), 2, ("1e+300",)),
    Case("step-float64-1e300", lambda d: _rt(d).step(*_float64_scene(1e300)), 2, ("depth max 1e+300 m",)),
    # -- messages that say what happened ----------------------------------------------------------
    Case("threads-numpy-int", _runtime("m.onnx", threads=np.int64(2)), 0),
    Case("stats-window-numpy-int", lambda d: _rt(d, stats_window=np.int32(10)).step(*_scene()), 0),
    Case(
        "stats-window-5e6", lambda d: _rt(d, stats_window=5_000_000), 2, ("stats_window 5000000", "1,000,000")
    ),
    Case("runtime-fifo", _runtime("fifo.onnx", backend="ort-fp32"), 2, ("is a FIFO", "regular file")),
    Case("runtime-folder", _runtime("folder.onnx"), 2, ("is a folder", "regular file")),
]


def _float64_scene(value: float) -> Tuple[np.ndarray, np.ndarray]:
    color, depth = _scene()
    depth = depth.astype(np.float64)
    depth[10, 10] = value
    return color, depth


def _mm(value: int) -> np.ndarray:
    return np.full((48, 64), value, np.uint16)


def _moved(pose: np.ndarray, by: float) -> np.ndarray:
    out = pose.copy()
    out[:3, 3] += by
    return out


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
    """Only what no live process holds locked is swept, whatever the PID in its name says."""
    import fcntl
    import subprocess
    import sys

    from edgeq import fileio

    dead = _dead_pid()
    stale = tmp_path / f".a.onnx.{dead}-0123abcd.edgeq.tmp"
    ours = tmp_path / f".a.onnx.{os.getpid()}-0123abcd.edgeq.tmp"  # our PID but nobody's lock: stale too
    held = tmp_path / f".a.onnx.{dead}-4567abcd.edgeq.tmp"  # a dead PID in its name, but locked: live
    other = tmp_path / ".a.onnx.zz.tmp"  # not edgeq's pattern: never touched
    for p in (stale, ours, held, other):
        p.write_bytes(b"partial")
    fd = os.open(str(held), os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        fileio.atomic_write_text(tmp_path / "b.json", "{}")
        assert not stale.exists() and not ours.exists() and held.exists() and other.exists()
    finally:
        os.close(fd)
    assert (tmp_path / "b.json").read_text() == "{}"
    # scratch folders: a killed run's (its lock died with it) goes; a live one's stays, as does a
    # folder without a lock file (an older edgeq's: nothing proves it dead)
    killed = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os, sys; from edgeq import fileio; print(fileio.run_scratch(sys.argv[1])); os._exit(0)",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    run = Path(killed.stdout.strip())
    (run / "edgeq-calib-x").mkdir()
    legacy = tmp_path / f"edgeq-run-{dead}-89abcdef"
    legacy.mkdir()
    assert fileio.sweep_stale_runs(tmp_path) == [run]
    assert not run.exists() and not run.with_name(run.name + ".lock").exists() and legacy.is_dir()
    live = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from edgeq import fileio; "
            "print(fileio.run_scratch(sys.argv[1]), flush=True); sys.stdin.read()",
            str(tmp_path),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        live_dir = Path(live.stdout.readline().strip())
        assert fileio.sweep_stale_runs(tmp_path) == []  # its PID may be anyone's here: the lock decides
        assert live_dir.is_dir() and legacy.is_dir()
    finally:
        live.communicate("", timeout=60)
    assert fileio.sweep_stale_runs(tmp_path) == [live_dir]  # its process ended without cleaning up


def test_scratch_lives_under_edgeq_scratch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from edgeq import fileio

    monkeypatch.setattr(fileio, "_run_dir", None)
    monkeypatch.setattr(fileio, "_run_lock", None)
    monkeypatch.setenv("EDGEQ_SCRATCH", str(tmp_path / "mine"))
    d = fileio.run_scratch()
    try:
        assert d.parent == (tmp_path / "mine").resolve() and d.name.startswith("edgeq-run-")
        assert (d.parent / (d.name + ".lock")).is_file()
    finally:
        fileio.remove_run_scratch()
    assert sorted(os.listdir(tmp_path / "mine")) == []
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("EDGEQ_SCRATCH", str(tmp_path / "file"))
    with pytest.raises(EdgeqError, match="EDGEQ_SCRATCH") as info:
        fileio.run_scratch()
    assert "\n" not in str(info.value)


# -- two runs in two PID namespaces, one TMPDIR ------------------------------------------------------
LONG_RUN = """
import sys, tempfile, time
from pathlib import Path
from edgeq.cli import guard
guard.begin()
d = tempfile.mkdtemp(prefix="edgeq-calib-")      # inside the run's scratch folder
(Path(d) / "rollouts.npy").write_text("finished work")
go = Path(sys.argv[1])
t0 = time.monotonic()
while not go.exists() and time.monotonic() - t0 < 60:
    time.sleep(0.02)
ok = (Path(d) / "rollouts.npy").read_text() == "finished work"
guard.end()
print("kept" if ok else "lost")
"""


def _unshare() -> List[str]:
    import subprocess

    for cmd in (["unshare", "--pid", "--fork"], ["unshare", "--pid", "--fork", "--map-root-user"]):
        try:
            r = subprocess.run(cmd + ["true"], capture_output=True, timeout=20)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if r.returncode == 0:
            return cmd
    pytest.skip("unshare --pid --fork is not available here (no user or PID namespaces)")


def test_two_runs_in_two_pid_namespaces_share_one_tmpdir(tmp_path: Path) -> None:
    """A run whose PID means nothing in the other namespace keeps its scratch folder while another
    edgeq run (which sweeps stale folders first) starts and ends beside it; both finish."""
    import subprocess
    import sys

    ns = _unshare()
    tmpdir = tmp_path / "shared-tmp"
    tmpdir.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), OMP_NUM_THREADS="1")
    env.pop("EDGEQ_SCRATCH", None)
    go = tmp_path / "go"
    # sh is PID 1 in its namespace, python PID 2: PID 2 does not exist in the second namespace
    first = subprocess.Popen(
        ns + ["sh", "-c", f'"{sys.executable}" -c "$0" "$1"; exit $?', LONG_RUN, str(go)],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        t0 = time.monotonic()
        while not any(p.name.endswith(".lock") for p in tmpdir.iterdir()) and time.monotonic() - t0 < 60:
            assert first.poll() is None, first.communicate()
            time.sleep(0.02)
        second = subprocess.run(
            ns
            + [
                sys.executable,
                "-c",
                "from edgeq.cli.app import main; main()",
                "init",
                "--arch",
                "fcn-80-3l",
                "-o",
                str(tmp_path / "n.pt"),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert second.returncode == 0, second.stderr[-800:]
        go.write_text("go")
        out, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 0 and out.strip() == "kept", err[-800:]
    assert sorted(p.name for p in tmpdir.iterdir() if p.name != ".ses") == []


# -- a calibrate killed after its rollouts does not roll out again -----------------------------------
def test_calibrate_killed_after_rollouts_resumes_from_them(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    pytest.importorskip("pybullet")
    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    env = dict(os.environ, TMPDIR=str(tmp_path), OMP_NUM_THREADS="1")
    args = [
        sys.executable,
        "-c",
        "from edgeq.cli.app import main; main()",
        "calibrate",
        "m.onnx",
        "-o",
        "q.onnx",
        "--images",
        "2",
        "--heldout",
        "2",
        "--method",
        "minmax",
    ]
    caches = tmp_path / "policy-states"
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120 and proc.poll() is None:
            if caches.is_dir() and len([p for p in caches.glob("*.npz")]) == 2:
                break
            time.sleep(0.01)
        if proc.poll() is not None:
            pytest.skip("calibrate finished before it could be killed")
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in caches.glob("*.npz")}
    assert len(stamps) == 2 and not (tmp_path / "q.onnx").exists()
    rerun = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-800:]
    assert {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in caches.glob("*.npz")
    } == stamps  # no new rollout
    from edgeq.runtime.onnx_meta import read_spec

    assert read_spec(tmp_path / "q.onnx")[1]["precision"] == "int8-qdq"
    left = sorted(
        p.name for p in tmp_path.iterdir() if p.name not in ("m.onnx", "q.onnx", "policy-states", ".ses")
    )
    assert left == [], left  # no scratch folder, lock, temp file or kept ranges left


def test_calibration_ranges_are_kept_for_the_rerun(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A calibrate that dies after its calibration pass keeps the ranges beside the output; the
    rerun uses them (ORT's calibrators are not called again) and removes them once written."""
    import importlib

    cal = importlib.import_module("edgeq.quant.ptq")
    ort_quant = importlib.import_module("edgeq.quant.ort_quant")
    CalibrationOptions = cal.CalibrationOptions

    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    plain = {"refine": 0} if "refine" in CalibrationOptions.__dataclass_fields__ else {}  # no float twin copy
    opts = CalibrationOptions(images=2, heldout=0, method="minmax", **plain)

    def die(*a: Any, **k: Any) -> Any:
        raise KeyboardInterrupt("killed after the calibration pass")

    with monkeypatch.context() as m:
        m.setattr(cal, "calibration_info", die)
        with pytest.raises(KeyboardInterrupt):
            cal.calibrate(tmp_path / "m.onnx", "synth", opts, tmp_path / "q.onnx")
    kept = sorted(tmp_path.glob("q.calib-*.ranges.json"))
    assert len(kept) == 1 and json.loads(kept[0].read_text()) and not (tmp_path / "q.onnx").exists()

    def again(*a: Any, **k: Any) -> Any:
        raise AssertionError("the calibration pass ran again")

    monkeypatch.setattr(ort_quant, "compute_ranges", again)
    r = cal.calibrate(tmp_path / "m.onnx", "synth", opts, tmp_path / "q.onnx")
    assert r.path.is_file() and sorted(tmp_path.glob("q.calib-*.ranges.json")) == []
    # other options (another method) are another pass: not the kept ranges
    from edgeq.ranges_cache import ranges_cache

    calib = (cal.resolve_source("synth", r.spec, 2, 0), [0, 1])
    other = CalibrationOptions(images=2, heldout=0, method="entropy", **plain)
    assert ranges_cache(tmp_path / "m.onnx", tmp_path / "q.onnx", calib, opts) != ranges_cache(
        tmp_path / "m.onnx", tmp_path / "q.onnx", calib, other
    )


def _savez_path(make: Callable[[Any], Any], path: Path) -> None:
    with open(path, "wb") as f:  # through an open file: np.savez keeps the exact name (no .npz added)
        make(f)


def test_corrupt_policy_state_cache_is_reported_once_and_rebuilt(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from edgeq.data import policy_states as ps

    shutil.copy(FIXTURES / "tiny-160.onnx", tmp_path / "m.onnx")
    calls: List[int] = []

    def rollout(model: Any, count: int, seed: int, options: Any = None, progress: bool = False) -> Any:
        calls.append(count)
        colors = np.full((count, 224, 224, 3), 7, np.uint8)
        depths = np.full((count, 224, 224), 0.02, np.float32)
        meta = {"model": str(model), "seed": seed, "count": count, "scenes": "random", "num_objects": 10}
        return ps.PolicyStates(colors, depths, ps._describe(meta), meta)

    monkeypatch.setattr(ps, "rollout_states", rollout)
    path = ps.cache_file(tmp_path / "m.onnx", 0, "random")
    path.parent.mkdir()
    good = np.savez  # a file of each broken kind, then the same call
    broken = {
        "truncated": lambda p: p.write_bytes(b"PK\x03\x04" + b"\0" * 40),
        "not-a-zip": lambda p: p.write_bytes(b"\x93NUMPY garbage"),
        "no-meta": lambda p: good(
            p, colors=np.zeros((2, 224, 224, 3), np.uint8), depths=np.zeros((2, 224, 224), np.float32)
        ),
        "bad-dtype": lambda p: good(
            p,
            colors=np.zeros((2, 224, 224, 3), np.float32),
            depths=np.zeros((2, 224, 224), np.float32),
            meta=np.asarray(json.dumps({"model": "m", "seed": 0, "count": 2, "scenes": "random"})),
        ),
        "deep-meta": lambda p: good(
            p,
            colors=np.zeros((2, 224, 224, 3), np.uint8),
            depths=np.zeros((2, 224, 224), np.float32),
            meta=np.asarray("[" * 50000 + "]" * 50000),
        ),
    }
    for kind, make in broken.items():
        make(path) if kind in ("truncated", "not-a-zip") else _savez_path(make, path)
        caplog.clear()
        calls.clear()
        with caplog.at_level("WARNING", logger="edgeq"):
            states = ps.policy_states(tmp_path / "m.onnx", 2, 0)
        notes = [r.getMessage() for r in caplog.records]
        assert calls == [2] and len(states) == 2, kind
        assert (
            len(notes) == 1
            and "\n" not in notes[0]
            and str(path) in notes[0]
            and "rolling out again" in notes[0]
        ), (kind, notes)
        calls.clear()
        assert len(ps.policy_states(tmp_path / "m.onnx", 2, 0)) == 2 and calls == [], (
            kind
        )  # rebuilt: read now
        with pytest.raises(EdgeqError, match="not readable"):  # given as data, the same file is an error
            make(path) if kind in ("truncated", "not-a-zip") else _savez_path(make, path)
            ps.load_cache(path)


# -- memory and time bounded: hostile inputs in a subprocess under setrlimit and a timeout ----------
MEMORY_CASES = [
    ("recipe-billion-laughs", ["run", "laughs.yaml"], "100,000 values"),
    ("recipe-deep-flow", ["run", "deep-flow.yaml"], "32"),
    (
        "bench-threads-huge",
        ["bench", "m.onnx", "-b", "ort-fp32", "--steps", "1", "--warmup", "0", "--threads", "100000"],
        "threads",
    ),
    ("evaluate-runs-huge", ["evaluate", "m.onnx", "--runs", "1000000000"], "runs"),
    ("metadata-deep-info", ["bench", "deep-info.onnx", "-b", "ort-fp32", "--steps", "1"], "deeper than 32"),
]


def _limits() -> None:
    import resource

    cap = 3 << 30  # 3 GiB of address space: the billion laughs alone took 4 GB before
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


@pytest.mark.parametrize("name, argv, words", MEMORY_CASES, ids=[c[0] for c in MEMORY_CASES])
def test_hostile_input_memory_and_time_bounded(
    name: str, argv: List[str], words: str, corpus: Path, tmp_path: Path
) -> None:
    import subprocess
    import sys

    before = _hashes(corpus)
    env = dict(os.environ, TMPDIR=str(tmp_path), OMP_NUM_THREADS="1")
    r = subprocess.run(
        ["timeout", "60", sys.executable, "-c", "from edgeq.cli.app import main; main()", *argv],
        cwd=corpus,
        env=env,
        capture_output=True,
        text=True,
        preexec_fn=_limits,
        timeout=90,
    )
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 2, (r.returncode, r.stderr[-800:])  # 124: hung; -9 / 137: killed for memory
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.stderr[-800:]
    assert "out of memory" not in lines[0]  # refused by its limit, not by the allocator
    assert _hashes(corpus) == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != ".ses") == []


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
