"""The cells graph on TensorRT (``edgeq build-engine X.int8.onnx --refine K``), on strict TensorRT
mocks whose engines keep their optimisation profile and input shapes as TensorRT does and execute
on ONNX Runtime (``surface_mock.OnnxEngines``). No NVIDIA GPU or TensorRT ran these: they check
edgeq's side (the profile asked for, the shapes set, the copies, the refusals, the Refiner's
choice), not TensorRT's kernels.

- the profile's max follows from the plan: a rotation with more blocks than
  ``blocks_per_rotation`` is re-scored whole (checked on ``plan_windows`` itself), and random
  needed-cell maps never send more blocks than the max;
- the builder gets one profile with an entry per cells-graph input, (1 | opt | max, its dims);
- the runner copies every input (border blocks, where the masks decide the values, equal ONNX
  Runtime's), sets every input's shape when the batch changes, refuses a batch outside the
  profile before any copy, and refuses an engine that is not what its sidecar says;
- the engine is fp32 with TF32 cleared (no FP16 flag, no fp16 copy of the graph): what runs is
  the fp32 cells graph, so near-ties FP16 cannot separate decide as on the CPU;
- Refiner beside a trt-* model: cells on the engine (through the ``trt-fp32`` backend) when it
  lies beside the file, else whole rotations with a note naming the command that builds it; its
  decisions equal the ONNX Runtime cells path; an engine of another cells graph, TensorRT or GPU
  is refused naming the command that rebuilds that engine.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256

pytest.importorskip("polygraphy", reason="polygraphy builds the engines (pip install 'edgeq[tensorrt]')")
pytest.importorskip("onnx", reason="the cells graph is made by the toolchain (onnx)")
ort = pytest.importorskip("onnxruntime")

from cells_files import BLOCK, SPEC, deploy  # noqa: E402


@pytest.fixture
def files(tmp_path):  # type: ignore[no-untyped-def]
    return deploy(tmp_path / "deploy")


def _geometry(files):  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine.twin import read_cells_graph

    return read_cells_graph(files["cells"])[0]


def _ort_cells(files, feeds):  # type: ignore[no-untyped-def]
    sess = ort.InferenceSession(str(files["cells"]), providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)[0]


def _windows(n: int, seed: int = 0) -> np.ndarray:
    """n windows (rotation, i0, j0), the four corners first (border blocks: the masks matter)."""
    hi = SPEC.output_size - BLOCK
    corners = [(0, 0, 0), (1, 0, hi), (2, hi, 0), (3, hi, hi)]
    rng = np.random.default_rng(seed)
    rows = corners + [
        (int(rng.integers(0, SPEC.num_rotations)), int(rng.integers(0, hi + 1)), int(rng.integers(0, hi + 1)))
        for _ in range(max(0, n - 4))
    ]
    return np.asarray(rows[:n], dtype=np.intp).reshape(-1, 3)


def _batch(seed: int = 0) -> np.ndarray:
    r = SPEC.input_size
    return np.random.default_rng(seed).standard_normal((SPEC.num_rotations, 4, r, r)).astype(np.float32)


# -- the profile's bound --------------------------------------------------------------------------
def test_max_blocks_is_what_the_plan_can_send(files) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine.cells import plan_windows
    from edgeq.runtime.trt.cells_engine import batch_range, blocks_per_rotation

    geo = _geometry(files)
    o, cost = SPEC.output_size, geo.block_cost
    kept = []  # w isolated cells (2 apart: one window each) in one rotation: windows or whole?
    for w in range(1, (o // 2) ** 2 + 1):
        needed = np.zeros((1, o, o), dtype=bool)
        for c in range(w):
            needed[0, 2 * (c // (o // 2)), 2 * (c % (o // 2))] = True
        rows, whole = plan_windows(needed, BLOCK, cost)
        assert (len(rows), whole) in ((w, []), (0, [0]))
        kept.append(len(rows) == w)
    per = blocks_per_rotation(geo)
    assert kept == [True] * per + [False] * (len(kept) - per) and per == 4
    entry = type("Cells", (), {"cap": 3, "windows_mean": 2.2})
    assert batch_range(geo, entry, SPEC.num_rotations) == (3, 3 * per)
    entry.cap, entry.windows_mean = 64, None  # cap above K: K rotations; no mean: the typical 8
    assert batch_range(geo, entry, SPEC.num_rotations) == (8, SPEC.num_rotations * per)
    rng = np.random.default_rng(3)
    for _ in range(200):  # no needed-cell map sends more blocks than the max
        needed = rng.random((SPEC.num_rotations, o, o)) < rng.uniform(0.01, 0.6)
        rows, _ = plan_windows(needed, BLOCK, cost)
        assert len(rows) <= SPEC.num_rotations * per


# -- build ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", ["8.5", "11.4.0.106"])
def test_build_gives_every_input_the_crop_block_profile(version, trt_world, files) -> None:  # type: ignore[no-untyped-def]
    from surface_mock import profile_shapes

    from edgeq.engine import build_cells_engine_cli, cells_engine_plan
    from edgeq.runtime.trt.engine_info import read_engine_info

    world = trt_world(version, onnx_engines=True)
    plan = cells_engine_plan(files["int8"])
    assert plan.engine_path == files["cells"].with_name("m.cells.trt-fp32.engine")
    assert (plan.batch_opt, plan.batch_max) == (3, 16)  # ceil(2.5); cap 4 x 4 blocks a rotation
    path, info = build_cells_engine_cli(plan)
    geo = _geometry(files)
    sides = geo.sides(BLOCK)
    tails = {"crops": (4, geo.crop, geo.crop)}
    for li, layer in enumerate(geo.layers):
        if layer.pad:
            tails[f"mask{li}_rows"] = (1, sides[li], 1)
            tails[f"mask{li}_cols"] = (1, 1, sides[li])
    (built,) = [profile_shapes(p) for p in world.added_profiles]
    assert built == {n: ((1,) + t, (3,) + t, (16,) + t) for n, t in tails.items()}
    back = read_engine_info(path)
    assert back == info and back.batch_range == [1, 3, 16] and back.output_shape == [16, 2, BLOCK, BLOCK]
    assert tuple(p["name"] for p in back.profile) == plan.input_names == tuple(tails)
    assert back.precision == "fp32" and back.source_onnx_sha256 == file_sha256(files["cells"])
    assert back.rebuild == "edgeq build-engine m.int8.onnx --precision int8 --refine 2"
    # fp32 arithmetic: no lower-precision flag, TF32 cleared by edgeq's hook, the graph unconverted
    assert world.flags() == [] and world.trt.BuilderFlag.TF32 in _cleared(world)
    assert b"edgeq_input_to_fp16" not in world.onnx.plans[path.read_bytes()]["model"]


def test_a_profile_without_every_input_is_refused(trt_world, files) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.trt import build

    world = trt_world("10.3.0", onnx_engines=True)
    inputs, _ = build._graph_io(files["cells"])
    profile = build.cells_profile(inputs, 2, 4, "m.cells.onnx")
    plan = build.plan_build((10, 3, 0), "fp16", None)
    options = build.EngineOptions(workspace=1 << 20)
    data = files["cells"].read_bytes()
    with pytest.raises(EdgeqError, match="not the optimisation profile's"):
        build._run_build(world.trt, (10, 3), "m.cells.onnx", data, plan, profile[:-1], options, None)
    assert build._run_build(world.trt, (10, 3), "m", data, plan, profile, options, None)
    with pytest.raises(EdgeqError, match="dynamic batch axis first"):
        build.cells_profile([("crops", [4, 4, 19, 19])], 1, 2, "x")


def test_a_file_without_its_cells_graph_is_refused_before_any_build(trt_world, files, run_cli) -> None:  # type: ignore[no-untyped-def]
    world = trt_world("8.5", onnx_engines=True)
    files["cells"].write_bytes(files["cells"].read_bytes() + b"\0")
    code, _, err = run_cli(["build-engine", files["int8"], "--precision", "int8", "--refine", "2"])
    assert code == 2 and "cells graph 'm.cells.onnx' is not the one 'm.int8.onnx' was calibrated" in err
    assert world.builder.build_serialized_network.call_count == 0
    files["cells"].unlink()
    code, _, err = run_cli(["build-engine", files["int8"], "--precision", "int8", "--refine", "2"])
    assert code == 2 and "which is missing beside it" in err


# -- the runner -----------------------------------------------------------------------------------
def _built(version, trt_world, files):  # type: ignore[no-untyped-def]
    from edgeq.engine import build_cells_engine_cli, cells_engine_plan

    world = trt_world(version, onnx_engines=True)
    path, _ = build_cells_engine_cli(cells_engine_plan(files["int8"]))
    return world, path


@pytest.mark.parametrize("version", ["8.5", "10.3.0"])
def test_runner_copies_every_input_and_sets_shapes_per_batch(version, trt_world, files) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine.cells import CellPlan
    from edgeq.runtime.trt.runner import CellsEngineRunner

    world, path = _built(version, trt_world, files)
    runner = CellsEngineRunner(path, SPEC)
    plan = CellPlan(_geometry(files))
    names = plan.input_names()
    assert runner.input_names == names and (runner.min_batch, runner.max_batch) == (1, 16)
    ctx = world.context
    at_load = [c.args for c in ctx.set_input_shape.call_args_list]
    assert sorted(a[0] for a in at_load) == sorted(names) and {tuple(a[1])[0] for a in at_load} == {16}
    batch = _batch(1)
    for n, calls in ((5, 7), (5, 0), (1, 7), (16, 7)):
        before = ctx.set_input_shape.call_count
        feeds = plan.feeds(batch, _windows(n, seed=n))
        got = runner.run(feeds)
        np.testing.assert_allclose(got, _ort_cells(files, feeds), rtol=0, atol=1e-6)
        assert ctx.set_input_shape.call_count - before == calls  # every input, only on a new batch
        assert world.onnx.executions[-1] == {k: v.shape for k, v in feeds.items()}
    assert world.cudart.calls[-(len(names) + 2) :] == ["h2d"] * len(names) + ["d2h", "sync"]
    runner.close()
    assert world.cudart.buffers == {}


def test_runner_refuses_batches_outside_the_profile_in_one_line(trt_world, files) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine.cells import CellPlan
    from edgeq.runtime.trt.runner import CellsEngineRunner

    world, path = _built("8.5", trt_world, files)
    runner = CellsEngineRunner(path, SPEC)
    plan = CellPlan(_geometry(files))
    batch = _batch(2)
    copies = len(world.cudart.calls)
    for n in (0, 17):
        with pytest.raises(EdgeqError) as e:
            runner.run(plan.feeds(batch, _windows(n)))
        msg = str(e.value)
        assert "takes (1..16, 4, 19, 19) for 'crops'" in msg and "its profile: batch 1..16, opt 3" in msg
        assert f"got ({n}, 4, 19, 19)" in msg and "\n" not in msg
    feeds = plan.feeds(batch, _windows(3))
    feeds["mask0_rows"] = feeds["mask0_rows"][:2]  # one input of another batch
    with pytest.raises(EdgeqError, match=r"for 'mask0_rows', got \(2, 1, 19, 1\)"):
        runner.run(feeds)
    with pytest.raises(EdgeqError, match="takes inputs"):
        runner.run({"crops": feeds["crops"]})
    assert len(world.cudart.calls) == copies  # nothing was copied for a refused call
    # the mock enforces the profile too: a shape past it is refused by "TensorRT" itself
    assert world.context.set_input_shape("crops", (17, 4, 19, 19)) is False
    runner.close()


def test_runner_refuses_an_engine_that_is_not_its_sidecar(trt_world, files, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.trt.engine_info import sidecar_path
    from edgeq.runtime.trt.runner import CellsEngineRunner, EngineRunner

    world, path = _built("8.5", trt_world, files)
    side = sidecar_path(path)
    facts = json.loads(side.read_text())
    wider = [dict(p, max=[32] + p["max"][1:]) for p in facts["profile"]]
    side.write_text(json.dumps(dict(facts, profile=wider, output_shape=[32, 2, 2, 2])))
    with pytest.raises(EdgeqError, match=r"engine input 'crops' has the profile min/opt/max"):
        CellsEngineRunner(path, SPEC)
    side.write_text(json.dumps(facts))
    deserialise = world.runtime.deserialize_cuda_engine.side_effect

    def half_mask(data):  # type: ignore[no-untyped-def]
        engine = deserialise(data)
        engine.get_tensor_dtype.side_effect = lambda n: (
            world.trt.DataType.HALF if n == "mask1_cols" else world.trt.DataType.FLOAT
        )
        return engine

    world.runtime.deserialize_cuda_engine.side_effect = half_mask
    with pytest.raises(EdgeqError, match="engine tensor 'mask1_cols' is .*edgeq engines have float32 I/O"):
        CellsEngineRunner(path, SPEC)
    assert world.cudart.buffers == {}  # a refused load frees what it took
    world.runtime.deserialize_cuda_engine.side_effect = deserialise
    side.write_text(json.dumps(dict(facts, profile=[])))
    with pytest.raises(EdgeqError, match="no input profile"):
        CellsEngineRunner(path, SPEC)
    side.write_text(json.dumps(facts))
    with pytest.raises(EdgeqError, match="engine I/O tensors"):
        EngineRunner(path)  # the single-input runner does not take it either


# -- the Refiner ----------------------------------------------------------------------------------
def _refiner(files, main, **kw):  # type: ignore[no-untyped-def]
    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.runtime.refine import RefineOptions, Refiner

    spec, info = read_spec(files["int8"])
    return Refiner(files["int8"], spec, info, main, RefineOptions(**kw))


def test_refiner_without_the_engine_runs_whole_rotations_and_names_the_command(trt_world, files) -> None:  # type: ignore[no-untyped-def]
    trt_world("8.5", onnx_engines=True)
    r = _refiner(files, "trt-int8")
    try:
        assert r.mode.kind == "rotations" and r.cells is None
        assert "no TensorRT engine of the cells graph beside 'm.int8.onnx' (m.cells.trt-fp32.engine" in r.note
        assert "'edgeq build-engine m.int8.onnx --precision int8 --refine 2' builds it" in r.note
        assert r.note in r.describe()
        assert "whole rotations on the twin's engine" in r.note
    finally:
        r.close()
    r = _refiner(files, "trt-int8", refine="cells")  # forced: the cells on the CPU, said
    try:
        assert r.mode.kind == "cells" and r.cells.name == "ort-fp32" and "the cells run on the CPU" in r.note
    finally:
        r.close()


@pytest.mark.parametrize("version", ["8.5", "10.3.0"])
def test_refiner_runs_the_cells_engine_and_decides_like_the_ort_cells_path(
    version, trt_world, files, run_cli
) -> None:  # type: ignore[no-untyped-def]
    world = trt_world(version, onnx_engines=True)
    code, out, err = run_cli(["build-engine", files["int8"], "--precision", "int8", "--refine", "2"])
    assert code == 0, err
    assert "m.cells.trt-fp32.engine (fp32)" in out and "7 inputs, crop blocks 1..16 (tuned for 3)" in out
    assert "m.trt-fp16.engine" in out  # the twin's engine too
    int8 = ort.InferenceSession(str(files["int8"]), providers=["CPUExecutionProvider"])
    depth = np.zeros(SPEC.heightmap_size, dtype=np.float32)
    trt = _refiner(files, "trt-int8")
    cpu = _refiner(files, "ort-int8", refine_backend="ort-fp32")
    try:
        assert trt.mode == cpu.mode and trt.mode.kind == "cells" and trt.note == ""
        assert trt.cells.name == "trt-fp32" and cpu.cells.name == "ort-fp32"
        assert "trt-fp32 (TensorRT " in trt.describe() and "fp32, TF32 off" in trt.describe()
        assert "m.cells.trt-fp32.engine: 1..16 blocks" in trt.describe()
        runs = len(world.onnx.executions)
        blocks = []
        for seed in range(8):
            batch = _batch(10 + seed)
            net8 = int8.run(None, {"heightmaps": batch})[0]
            a, coarse_a, rec_a = trt.decide(batch, net8, depth, None)
            b, coarse_b, rec_b = cpu.decide(batch, net8, depth, None)
            assert a.key() == b.key() and abs(a.q - b.q) <= 1e-5
            np.testing.assert_allclose(coarse_a, coarse_b, rtol=0, atol=1e-5)
            assert (rec_a.windows, rec_a.whole) == (rec_b.windows, rec_b.whole)
            blocks.append(rec_a.windows)
        cells_runs = [e for e in world.onnx.executions[runs:] if "crops" in e]
        assert [e["crops"][0] for e in cells_runs] == [n for n in blocks if n]  # one call a step
        assert len(set(blocks) - {0}) >= 2, blocks  # batches of several sizes went through
    finally:
        trt.close()
        cpu.close()


def test_mock_engines_enforce_shapes_and_addresses(trt_world, files) -> None:  # type: ignore[no-untyped-def]
    """What the runner is held to: no execute before every input's shape and every address."""
    world, path = _built("8.5", trt_world, files)
    engine = world.runtime.deserialize_cuda_engine(path.read_bytes())
    ctx = engine.create_execution_context()
    names = [engine.get_tensor_name(i) for i in range(engine.num_io_tensors)]
    assert ctx.execute_async_v3(0) is False  # nothing set
    bufs = {}
    for n in names:
        shape = [16 if d == -1 else d for d in engine.get_tensor_shape(n)]
        bufs[n] = np.zeros(shape, dtype=np.float32)
        assert ctx.set_tensor_address(n, bufs[n].ctypes.data)
    for n in names[:-2]:
        assert ctx.set_input_shape(n, (2,) + tuple(engine.get_tensor_shape(n))[1:])
    assert ctx.execute_async_v3(0) is False  # the last input's shape is not set
    assert tuple(ctx.get_tensor_shape(names[-1]))[0] == -1
    n = names[-2]
    assert ctx.set_input_shape(n, (2,) + tuple(engine.get_tensor_shape(n))[1:])
    assert ctx.execute_async_v3(0) is True and tuple(ctx.get_tensor_shape(names[-1])) == (2, 2, 2, 2)
    assert ctx.set_input_shape("crops", (2, 4, 19, 20)) is False  # a fixed dim


def _cleared(world):  # type: ignore[no-untyped-def]
    """The BuilderFlags the build cleared on its config."""
    return [c.args[0] for c in world.config.clear_flag.call_args_list]


# -- TensorRT paths: the rebuild hint, a rebuilt twin's profile, the cells engine like fp32 ------------
def test_a_stale_cells_engine_names_the_command_that_rebuilds_it(trt_world, files, run_cli) -> None:  # type: ignore[no-untyped-def]
    """Built by another TensorRT, or from another cells graph: refused, and the hint is the
    command that builds that engine (both readings of 'build-engine MODEL.onnx' fail on it)."""
    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.runtime.refine.twin import refine_record
    from edgeq.runtime.trt.cells_engine import open_engine
    from edgeq.runtime.trt.engine_info import sidecar_path

    trt_world("8.5", onnx_engines=True)
    code, _, err = run_cli(["build-engine", files["int8"], "--precision", "int8", "--refine", "2"])
    assert code == 0, err
    engine = files["cells"].with_name("m.cells.trt-fp32.engine")
    spec, info = read_spec(files["int8"])
    entry = refine_record(info, "m.int8.onnx", spec.num_rotations)
    names = _plan_names(files)
    command = "'edgeq build-engine m.int8.onnx --precision int8 --refine 2'"
    open_engine(engine, names, files["int8"], entry, spec).close()  # as built: it opens
    other = type("Entry", (), {"default_k": 2, "cells": type("C", (), {"sha256": "0" * 64})})
    with pytest.raises(EdgeqError, match="built from another cells graph") as e:
        open_engine(engine, names, files["int8"], other, spec)
    assert command in str(e.value)
    trt_world("10.3.0", onnx_engines=True)  # another TensorRT on this machine now
    with pytest.raises(EdgeqError, match="TensorRT 8.5.* built it, this is TensorRT 10.3.0") as e:
        open_engine(engine, names, files["int8"], entry, spec)
    assert command in str(e.value) and "\n" not in str(e.value)
    facts = json.loads(sidecar_path(engine).read_text())
    sidecar_path(engine).write_text(json.dumps(dict(facts, rebuild="")))  # an engine that records none
    with pytest.raises(EdgeqError, match="--precision int8 --refine K"):
        open_engine(engine, names, files["int8"], entry, spec)


def _plan_names(files):  # type: ignore[no-untyped-def]
    from edgeq.runtime.refine.cells import CellPlan

    return CellPlan(_geometry(files)).input_names()


def test_a_rebuilt_twin_engine_keeps_its_profile(trt_world, files, run_cli) -> None:  # type: ignore[no-untyped-def]
    """The twin's engine of --refine takes 1..K rotations tuned for k; when the trt-fp16 backend
    rebuilds it (stale: another TensorRT), the rebuilt one has the same range and command."""
    from edgeq.runtime import backends
    from edgeq.runtime.trt.engine_info import read_engine_info

    trt_world("8.5", onnx_engines=True)
    code, _, err = run_cli(["build-engine", files["int8"], "--precision", "int8", "--refine", "2"])
    assert code == 0, err
    twin_engine = files["twin"].with_name("m.trt-fp16.engine")
    built = read_engine_info(twin_engine)
    assert built.batch_range == [1, 2, SPEC.num_rotations] and "--refine 2" in built.rebuild
    world = trt_world("10.3.0", onnx_engines=True)  # the engine is stale here
    backend, _, _ = backends.open_backend("trt-fp16", files["twin"])
    try:
        assert world.builder.build_serialized_network.call_count == 1  # rebuilt
        again = read_engine_info(twin_engine)
        assert again.trt_version.startswith("10.3") and again.batch_range == built.batch_range
        assert again.rebuild == built.rebuild and backend.any_batch
        r = SPEC.input_size
        out = backend.infer({"heightmaps": np.zeros((2, 4, r, r), dtype=np.float32)})  # a re-score of 2
        assert out["q"].shape == (2, 2, SPEC.output_size, SPEC.output_size)
    finally:
        backend.close()


@pytest.mark.parametrize("version", ["8.5", "10.16.1.11", "11.4.0.106"])
def test_the_cells_engine_is_fp32_on_every_tensorrt(version, trt_world, files) -> None:  # type: ignore[no-untyped-def]
    """Strongly typed (10.12+) or not: the cells engine runs the fp32 graph with TF32 cleared, so on
    a near-tie it gives the fp32 values (the mock executes the graph the build was given)."""
    from edgeq.runtime import backends
    from edgeq.runtime.refine.cells import CellPlan

    world, path = _built(version, trt_world, files)
    assert world.flags() == [] and world.trt.BuilderFlag.TF32 in _cleared(world)
    assert world.onnx.plans[path.read_bytes()]["model"] == files["cells"].read_bytes()
    cells, _, info = backends.open_backend("trt-fp32", path)
    try:
        assert info["kind"] == "cells" and cells.facts()["compute"] == "fp32"
        feeds = CellPlan(_geometry(files)).feeds(_batch(4), _windows(5))
        got = cells.infer(feeds)[cells.output_name]
        np.testing.assert_allclose(got, _ort_cells(files, feeds), rtol=0, atol=1e-6)
    finally:
        cells.close()
