"""Cell re-scoring (edgeq.runtime.refine: cells, rule, the path choice) against independent references.

- The cells graph's Q at a block of cells equals torch's full forward pass of the same network
  (BatchNorm in eval mode, unfolded: an independent computation) at those cells: random cells,
  the four corners and edges (border cells, where the masks stand in for the convs' zero
  padding), every rotation, two zoo architectures. Tolerance: the exporter's own parity bound,
  1e-4 of the output range (float32 sums of up to 5*5*256 products per output over 9 convs, in
  another order than torch's; measured errors are ~1e-6).
- The pixel rule's decision equals the brute-force argmax of the full float Q volume (numpy over
  ``Postprocessor.full_q``, not the candidate-row shortcut) whenever the bound covers the float
  decision's INT8 gap, second-best rule included; no pixel within the bound is left without its
  whole bilinear support re-scored, and no other cell is re-scored (brute force over every
  heightmap pixel).
- The path choice follows the measured order (stub timings, no timer in the test).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from decisions import assert_same_decision, assert_same_or_tied

from edgeq.errors import EdgeqError
from edgeq.fileio import file_sha256
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.refine import CellRule, FloatSide, Mode, StepInput, pixel_gap, plan_windows, refined_step
from edgeq.runtime.refine.cells import CellPlan, cover

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


#: The twin on the reference's own backend: ``refine_backend="auto"`` picks the faster fp32 backend
#: by measuring, and OpenVINO's fp32 convolutions round differently from ONNX Runtime's, so which
#: one wins on a busy machine must not decide a test that compares Q values with ort-fp32's.
TWIN_ON = "ort-fp32"
EPS32 = float(np.finfo(np.float32).eps)


def rounding(q: np.ndarray) -> float:
    """fp32 rounding between two evaluations of the same bilinear maps (the runtime's candidate
    rows or a batch of k, against the full volume or a batch of 16): 8 ulp of the largest |Q|, times
    4 for the two paths' orders of summation."""
    return 4 * 8 * EPS32 * max(1.0, float(np.abs(q).max()))


def crop_error(q: np.ndarray) -> float:
    """A cell's Q through the cells graph against the full pass: the exporter's parity bound, 1e-4
    of the output range (module docstring)."""
    return 1e-4 * max(1.0, float(np.ptp(q)))


def zoo_pair(arch: str, folder: Path, seed: int):  # type: ignore[no-untyped-def]
    """A zoo network with random weights and non-trivial BatchNorm statistics, and its export."""
    from conftest_runtime import zoo_net

    from edgeq.export.onnx_export import export_module
    from edgeq.models import default_spec

    model = zoo_net(arch, seed)
    spec = default_spec(arch)
    path = export_module(model, spec, folder / f"{arch}.onnx").path
    return model, spec, path


@pytest.fixture(scope="module")
def nets(tmp_path_factory):  # type: ignore[no-untyped-def]
    folder = tmp_path_factory.mktemp("cells")
    return {arch: zoo_pair(arch, folder, seed) for seed, arch in enumerate(("fcn-80-3l", "fcn-160-4l"))}


@pytest.mark.parametrize("arch", ["fcn-80-3l", "fcn-160-4l"])
@pytest.mark.parametrize("block", [1, 3, 4])
def test_cells_equal_the_full_torch_pass(nets, arch, block) -> None:  # type: ignore[no-untyped-def]
    from edgeq.quant.cells_graph import make_cells_model

    model, spec, path = nets[arch]
    cells, geo = make_cells_model(onnx.load(str(path)), spec.input_size, "0" * 64, block)
    assert geo.stride == spec.input_size // spec.output_size and geo.output_size == spec.output_size
    rng = np.random.default_rng(block)
    K = spec.num_rotations
    batch = rng.normal(size=(K, 4, spec.input_size, spec.input_size)).astype(np.float32)
    with torch.no_grad():
        ref = model(torch.from_numpy(batch)).numpy()
    plan = CellPlan(geo)
    hi = spec.output_size - block
    edges = [(0, 0), (0, hi), (hi, 0), (hi, hi), (0, hi // 2), (hi // 2, 0), (hi, hi // 2), (hi // 2, hi)]
    wins = [(k, i, j) for k in range(K) for i, j in edges[k % 4 : k % 4 + 3]]
    wins += [
        (int(k), int(i), int(j))
        for k, i, j in zip(rng.integers(0, K, 24), rng.integers(0, hi + 1, 24), rng.integers(0, hi + 1, 24))
    ]
    windows = np.asarray(wins, dtype=np.intp)
    sess = ort.InferenceSession(cells.SerializeToString(), providers=["CPUExecutionProvider"])
    q = sess.run(None, plan.feeds(plan.padded(batch), windows))[0]
    tol = 1e-4 * float(ref.max() - ref.min())
    for w, (k, i, j) in enumerate(windows):
        np.testing.assert_allclose(q[w], ref[k, :, i : i + block, j : j + block], rtol=0, atol=tol)


def test_cell_costs_follow_the_receptive_field(nets) -> None:  # type: ignore[no-untyped-def]
    """FCN 160-4L by hand: 93-pixel field, stride 8, crop 93 + 8 (m - 1); MACs by the cone formula."""
    from edgeq.quant.cells_graph import geometry

    _, spec, path = nets["fcn-160-4l"]
    g = geometry(onnx.load(str(path)), spec.input_size, block=3)
    assert (g.field, g.stride, g.crop) == (93, 8, 109)
    # sum over layers of C_in*C_out*k^2 * (r_l + c_l (m - 1))^2, r and c from docs/design.md §6.5
    convs = [
        (4, 32, 5),
        (32, 32, 5),
        (32, 64, 5),
        (64, 64, 5),
        (64, 128, 3),
        (128, 128, 3),
        (128, 256, 3),
        (256, 256, 3),
    ]
    r, c = (45, 41, 19, 15, 7, 5, 3, 1), (4, 4, 2, 2, 1, 1, 1, 1)
    for m in (1, 3):
        want = (
            sum(ci * co * k * k * (rl + cl * (m - 1)) ** 2 for (ci, co, k), rl, cl in zip(convs, r, c))
            + 256 * 2 * m * m
        )
        assert g.block_macs(m) == want
    assert g.rotation_macs == 872652800 and abs(g.block_macs(1) / g.rotation_macs - 0.116) < 0.001


def _chain_with(op: str) -> onnx.ModelProto:
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.ones((2, 4, 3, 3), np.float32), "w")
    nodes = [helper.make_node("Conv", ["x", "w"], ["a"], pads=[1, 1, 1, 1])]
    if op == "MaxPool":
        nodes.append(helper.make_node("MaxPool", ["a"], ["y"], kernel_shape=[2, 2], strides=[2, 2]))
    else:  # a skip connection: Concat of two branches
        nodes += [
            helper.make_node("Relu", ["a"], ["b"]),
            helper.make_node("Concat", ["a", "b"], ["y"], axis=1),
        ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        initializer=[w],
    )
    return helper.make_model(graph)


@pytest.mark.parametrize("op", ["MaxPool", "Concat"])
def test_a_field_that_cannot_be_derived_is_refused_in_one_line(op) -> None:  # type: ignore[no-untyped-def]
    """VPG's DenseNet has pooling, concatenations and upsampling between its convs."""
    from edgeq.quant.cells_graph import geometry

    with pytest.raises(EdgeqError, match="receptive field") as e:
        geometry(_chain_with(op), 8)
    assert "\n" not in str(e.value) and "whole-rotation" in str(e.value)


def test_cover_takes_every_needed_cell_once_per_window() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        needed = rng.random((20, 20)) < rng.uniform(0.0, 0.1)
        wins = cover(needed, 4)
        got = np.zeros_like(needed)
        for i, j in wins:
            assert 0 <= i <= 16 and 0 <= j <= 16
            got[i : i + 4, j : j + 4] = True
        assert (got | ~needed).all()
        assert len(wins) <= int(needed.sum())
    rows, whole = plan_windows(np.ones((3, 20, 20), bool), 4, 0.225)
    assert whole == [0, 1, 2] and len(rows) == 0  # 25 windows cost more than a whole rotation


# -- the pixel rule, brute force -----------------------------------------------------------------
def brute(q: np.ndarray, exclude=None):  # type: ignore[no-untyped-def]
    m = q.copy()
    if exclude is not None:
        m[tuple(exclude)] = -np.inf
    return tuple(int(v) for v in np.unravel_index(int(np.argmax(m)), q.shape))


def case(spec, rng, noise):  # type: ignore[no-untyped-def]
    K, o = spec.num_rotations, spec.output_size
    f = rng.normal(0.0, 0.05, (K, 2, o, o)).astype(np.float32)
    for _ in range(5):
        k, p, r, c = (
            rng.integers(K),
            rng.integers(2),
            rng.integers(0, o),
            rng.integers(0, o),
        )  # border bumps too
        f[k, p, max(0, r - 1) : r + 2, max(0, c - 1) : c + 2] += rng.uniform(0.5, 1.0)
    return f, (f + rng.normal(0.0, noise, f.shape)).astype(np.float32)


def run_cells(post, rule, f, n8, bound, cap, prev=None, block=4):  # type: ignore[no-untyped-def]
    calls = []

    def cells_infer(w: np.ndarray) -> np.ndarray:
        calls.append(len(w))
        return np.stack([f[k, :, i : i + block, j : j + block] for k, i, j in w])

    depth = np.zeros(post.spec.heightmap_size, np.float32)
    side = FloatSide(lambda sel: f[sel], cells_infer, rule, block, 0.225)
    out = refined_step(post, Mode("cells", bound=float(bound), cap=cap), StepInput(n8, depth, prev), side)
    assert len(calls) <= 1  # all blocks of a step in one call
    return out


def test_cells_decision_is_the_float_decision_when_the_bound_covers_its_gap(spec) -> None:  # type: ignore[no-untyped-def]
    post, rule = Postprocessor(spec), CellRule(Postprocessor(spec))
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(30):
        f, n8 = case(spec, rng, noise=0.1)
        qf, q8 = post.full_q(post.unrotate(f)), post.full_q(post.unrotate(n8))
        want = brute(qf)
        gap = float(q8.max() - q8[want])  # brute-force pixel gap
        assert abs(pixel_gap(post, post.unrotate(n8), want) - gap) <= 1e-5
        act, coarse, rec = run_cells(post, rule, f, n8, gap + 1e-6, spec.num_rotations)
        assert_same_decision(act.key(), qf, rounding(qf))
        assert abs(act.q - float(qf[want])) <= rounding(qf)
        assert rec.float_work < spec.num_rotations
        # second-best rule on float values: the float runner-up when the best repeats
        from edgeq.runtime.action import Action

        prev = Action(
            spec.primitives[want[0]], want[1], want[1] * 22.5, (want[2], want[3]), 0.0, (0.0, 0.0, 0.0)
        )
        want2 = brute(qf, want)
        q8x = q8.copy()
        q8x[want] = -np.inf
        gap2 = float(q8x.max() - q8[want2])
        act2, _, _ = run_cells(post, rule, f, n8, max(gap2, 0.0) + 1e-6, spec.num_rotations, prev=prev)
        assert_same_decision(act2.key(), qf, rounding(qf), previous=want)
        checked += 1
    assert checked == 30


def test_no_pixel_within_the_bound_is_left_unscored(spec) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    rule = CellRule(post)
    rng = np.random.default_rng(1)
    K = spec.num_rotations
    for n in range(10):
        _, n8 = case(spec, rng, noise=0.1)
        c8 = post.unrotate(n8)
        q8 = post.full_q(c8)
        threshold = float(q8.max()) - float(rng.uniform(0.0, 0.3))
        rotations = np.argsort(-q8.max(axis=(0, 2, 3)))[: 1 + n % K]
        exact = rule.exact_in_heightmap(rule.needed(c8, threshold, rotations))
        for p, k, y, x in zip(*np.nonzero(q8 >= threshold)):
            if k not in rotations:
                continue
            rows, cols = np.flatnonzero(post.Ay[y]), np.flatnonzero(post.Ax[x])
            assert exact[k][np.ix_(rows, cols)].all(), (p, k, y, x)


def test_cells_needed_are_exactly_the_supports_of_the_pixels_within_the_bound(spec) -> None:  # type: ignore[no-untyped-def]
    """Not a superset either: every cell re-scored is a corner of some pixel whose INT8 Q (brute
    force, ``full_q``) is within the bound, in one of the rotations kept."""
    post = Postprocessor(spec)
    rule = CellRule(post)
    rng = np.random.default_rng(2)
    K, o = spec.num_rotations, post.o
    for n in range(8):
        _, n8 = case(spec, rng, noise=0.1)
        c8 = post.unrotate(n8)
        q8 = post.full_q(c8)
        # a threshold no pixel lies within 1e-5 of the Q range of: float32 sums in another order
        # (BLAS kernels differ between CPUs) move a pixel by a few ulp (~1e-7), never across it
        threshold = float(q8.max()) - float(rng.uniform(0.0, 0.3))
        while np.abs(q8 - threshold).min() <= 1e-5 * float(np.ptp(q8)):
            threshold -= 1e-4 * float(np.ptp(q8))
        rotations = np.argsort(-q8.max(axis=(0, 2, 3)))[: 1 + 3 * n % K]
        want = np.zeros((K, o, o), dtype=bool)  # heightmap frame
        for _, k, y, x in zip(*np.nonzero(q8 >= threshold)):
            if k in rotations:
                want[k][np.ix_(np.flatnonzero(post.Ay[y]), np.flatnonzero(post.Ax[x]))] = True
        flat = np.zeros(K * o * o + 1, dtype=bool)
        flat[post._gather[want.reshape(-1)]] = True  # -> network-output cells (last slot: outside)
        got = rule.needed(c8, threshold, rotations)
        assert np.array_equal(got, flat[:-1].reshape(K, o, o)), n


# -- the Runtime on real files: fp32 twin, INT8 copy and cells graph ------------------------------
@pytest.fixture(scope="module")
def deployed(nets, tmp_path_factory):  # type: ignore[no-untyped-def]
    from conftest_runtime import quantize_qdq, tabletop_scenes

    from edgeq.quant.cells_graph import write_cells_model

    _, spec, fp32 = nets["fcn-80-3l"]
    folder = tmp_path_factory.mktemp("deploy")
    scenes = tabletop_scenes(spec, 10, seed=5)
    int8 = quantize_qdq(fp32, folder / "m.int8.onnx", spec, scenes[:6])
    from edgeq.runtime.digest import seal

    proto = onnx.load(str(int8))
    seal(proto)  # the quantizer copied the fp32 file's weight digest; this file's own
    onnx.save(proto, str(int8))
    twin = folder / fp32.name
    shutil.copy(fp32, twin)
    cells = folder / "m.cells.onnx"
    write_cells_model(twin, cells, spec.input_size, file_sha256(twin))
    return spec, fp32, int8, twin, cells, scenes


def name_twin(int8: Path, twin: Path, cells: Path, bound: float, dest: Path, cap: int = 16, **more) -> Path:  # type: ignore[no-untyped-def]
    proto = onnx.load(str(int8))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["refine"] = {
                "format": 2,
                "float_model": twin.name,
                "float_sha256": file_sha256(twin),
                "default": "cells",
                "default_k": 4,
                "bound": 1.0,
                "max_rotations": 16,
                "cells": {
                    "model": cells.name,
                    "sha256": file_sha256(cells),
                    "bound": bound,
                    "cap": cap,
                    **more,
                },
            }
            e.value = json.dumps(info)
    from edgeq.runtime.digest import seal

    seal(proto)  # the quantizer copied the fp32 file's weight digest; this file's own
    onnx.save(proto, str(dest))
    return dest


def test_runtime_cells_decides_like_fp32(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    wide = name_twin(int8, twin, cells, 10.0, twin.parent / "wide.int8.onnx")
    with Runtime(fp32, backend="ort-fp32") as ref, Runtime(
        wide, backend="ort-int8", refine_backend=TWIN_ON
    ) as rt:
        assert rt.refine_mode.kind == "cells" and "cells" in rt.describe()
        decided = 0
        for color, depth in scenes:
            want = ref.step(color, depth, previous=None)
            got = rt.step(color, depth, previous=None)  # every rotation whole: a batch of 16 as fp32's
            decided += assert_same_or_tied(got.key(), ref.last_q, rounding(ref.last_q))
            assert abs(got.q - want.q) <= rounding(ref.last_q)
        assert decided >= len(scenes) // 2
        assert rt.refine_stats()["float_work_mean"] == 16.0 and "float work" in rt.stats_text()  # all whole
    # a bound below the Q span: cell blocks; the decision is fp32's wherever the bound covers the
    # pixel gap of fp32's decision in the plain INT8 maps (measured here by brute force)
    with Runtime(int8, backend="ort-int8", refine=0) as plain:
        spans = []
        for color, depth in scenes:
            plain.step(color, depth, previous=None)
            spans.append(float(plain.last_q.max() - plain.last_q.min()))
    bound = 0.03 * min(spans)
    tight = name_twin(int8, twin, cells, bound, twin.parent / "tight.int8.onnx")
    covered = 0
    with Runtime(fp32, backend="ort-fp32") as ref, Runtime(
        tight, backend="ort-int8", refine_backend=TWIN_ON
    ) as rt, Runtime(int8, backend="ort-int8", refine=0) as plain:
        for color, depth in scenes:
            want = ref.step(color, depth, previous=None)
            plain.step(color, depth, previous=None)
            q8 = plain.last_q
            got = rt.step(color, depth, previous=None)
            if float(q8.max() - q8[want.key()]) <= bound:
                covered += 1
                assert_same_or_tied(got.key(), ref.last_q, crop_error(ref.last_q))
        assert rt.refine_stats()["windows_mean"] > 0 and rt.refine_stats()["float_work_mean"] < 16
    assert covered >= 3
    with Runtime(wide, backend="ort-int8", refine="twin", refine_backend=TWIN_ON) as tw, Runtime(
        fp32, backend="ort-fp32"
    ) as ref:
        color, depth = scenes[0]
        got = tw.step(color, depth)
        ref.step(color, depth)
        assert_same_or_tied(got.key(), ref.last_q, rounding(ref.last_q))
        assert tw.refine_mode.kind == "twin" and "as asked" in tw.describe()


def test_missing_or_other_cells_graph_is_one_line(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    dest = tmp_path / "d"
    dest.mkdir()
    shutil.copy(twin, dest / twin.name)
    f = name_twin(int8, twin, cells, 0.1, dest / "x.int8.onnx")
    with pytest.raises(EdgeqError, match="cells graph 'm.cells.onnx', which is missing beside it") as e:
        Runtime(f, backend="ort-int8")
    assert "\n" not in str(e.value)
    shutil.copy(twin, dest / cells.name)  # another file under that name
    with pytest.raises(EdgeqError, match="sha256 differs"):
        Runtime(f, backend="ort-int8")
    with Runtime(f, backend="ort-int8", refine=4) as rt:  # whole rotations need only the twin
        assert rt.refine_mode == Mode("rotations", k=4)


# -- one identity: the INT8 file, its twin and its cells graph -------------------------------------
def other_twin(twin: Path, dest: Path) -> Path:
    """Another model of the same architecture: the twin with its first conv's weights scaled."""
    proto = onnx.load(str(twin))
    w = max(proto.graph.initializer, key=lambda t: len(t.raw_data))
    w.raw_data = (np.frombuffer(w.raw_data, np.float32) * 1.5).astype(np.float32).tobytes()
    onnx.save(proto, str(dest))
    return dest


def test_another_models_cells_graph_is_refused_though_its_sha256_was_rewritten(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The cells graph of another twin under the expected name, its sha256 written into the INT8
    file's record and the file sealed again: the graph names the twin it was cut from."""
    from edgeq.quant.cells_graph import write_cells_model
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    dest = tmp_path / "d"
    dest.mkdir()
    shutil.copy(twin, dest / twin.name)
    other = other_twin(twin, tmp_path / "other.onnx")
    write_cells_model(other, dest / cells.name, spec.input_size, file_sha256(other))
    f = name_twin(int8, dest / twin.name, dest / cells.name, 0.1, dest / "x.int8.onnx")
    with pytest.raises(EdgeqError, match="cut from another twin than 'm.onnx'|fcn-80-3l.onnx") as e:
        Runtime(f, backend="ort-int8", refine_backend=TWIN_ON)
    assert "\n" not in str(e.value) and "cells graph 'm.cells.onnx'" in str(e.value)
    with Runtime(f, backend="ort-int8", refine=0) as rt:  # plain INT8 still runs when asked
        assert rt.refine_mode.kind == "plain"


def test_another_twin_is_refused_against_the_calibration_record(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Another twin under the twin's name, its sha256 rewritten into the refine record and the file
    sealed again: the calibration record names the fp32 file the INT8 file was made from."""
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    dest = tmp_path / "d"
    dest.mkdir()
    real = name_twin(int8, twin, cells, 0.1, dest / "real.int8.onnx")
    proto = onnx.load(str(real))
    other = other_twin(twin, dest / twin.name)
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info.setdefault("calibration", {})["fp32_sha256"] = file_sha256(twin)
            info["refine"]["float_sha256"] = file_sha256(other)
            info["refine"]["default"], info["refine"]["default_k"] = "fixed", 2
            del info["refine"]["cells"]
            e.value = json.dumps(info)
    from edgeq.runtime.digest import seal

    seal(proto)
    onnx.save(proto, str(dest / "x.int8.onnx"))
    with pytest.raises(EdgeqError, match="differs from the fp32 file it was calibrated from") as e:
        Runtime(dest / "x.int8.onnx", backend="ort-int8", refine="twin", refine_backend=TWIN_ON)
    assert "\n" not in str(e.value)


def test_a_changed_refine_bound_is_refused_as_corrupted(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """One byte of the refine record changed in place (bound 0.000244 -> 0.000144): the file's digest
    covers its metadata, as it covers a weight."""
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    f = name_twin(int8, twin, cells, 0.000244, twin.parent / "flip.int8.onnx")
    with Runtime(f, backend="ort-int8", refine_backend=TWIN_ON) as rt:
        assert rt.refine_mode.bound == 0.000244
    raw = f.read_bytes()
    assert raw.count(b"0.000244") == 1
    bad = twin.parent / "flipped.int8.onnx"
    bad.write_bytes(raw.replace(b"0.000244", b"0.000144"))
    with pytest.raises(EdgeqError, match="is corrupted") as e:
        Runtime(bad, backend="ort-int8", refine_backend=TWIN_ON)
    assert "\n" not in str(e.value)


def test_a_cells_graph_whose_inputs_do_not_fit_its_geometry_is_refused_at_open(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The cells graph's recorded geometry says block 2 (crops of another side) while its graph takes
    block 4 crops: refused in one line when the Runtime opens, not by the backend at the first step."""
    from edgeq.runtime import Runtime
    from edgeq.runtime.refine import CellGeometry

    spec, fp32, int8, twin, cells, scenes = deployed
    dest = tmp_path / "d"
    dest.mkdir()
    shutil.copy(twin, dest / twin.name)
    proto = onnx.load(str(cells))
    for e in proto.metadata_props:
        if e.key == "edgeq.cells":
            geo = json.loads(e.value)
            assert geo["block"] == 4
            geo["block"] = 2
            geo["crop"] = CellGeometry(CellGeometry.from_dict(json.loads(e.value), "x").layers, 2).crop
            e.value = json.dumps(geo)
    onnx.save(proto, str(dest / cells.name))
    f = name_twin(int8, dest / twin.name, dest / cells.name, 0.1, dest / "x.int8.onnx")
    with pytest.raises(EdgeqError, match="its recorded geometry") as e:
        Runtime(f, backend="ort-int8", refine_backend=TWIN_ON)
    assert "\n" not in str(e.value) and "m.cells.onnx" in str(e.value)


def test_a_count_beyond_what_the_plan_can_send_is_refused(deployed, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """windows_mean = 1e6 (the path choice would measure a step of that many blocks: tens of GiB)."""
    from edgeq.runtime import Runtime

    spec, fp32, int8, twin, cells, scenes = deployed
    f = name_twin(int8, twin, cells, 0.1, twin.parent / "huge.int8.onnx", windows_mean=1e6)
    with pytest.raises(EdgeqError, match="'cells.windows_mean' is 1e\\+06; expected at most") as e:
        Runtime(f, backend="ort-int8", refine_backend=TWIN_ON)
    assert "\n" not in str(e.value)
    ok = name_twin(int8, twin, cells, 0.1, twin.parent / "fine.int8.onnx", windows_mean=6.0)
    with Runtime(ok, backend="ort-int8", refine_backend=TWIN_ON) as rt:
        assert rt.refine_mode.kind == "cells"


# -- the path choice ------------------------------------------------------------------------------
def test_path_choice_follows_the_measured_order(deployed, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime import Runtime
    from edgeq.runtime.refine import refiner as paths

    spec, fp32, int8, twin, cells, scenes = deployed
    f = name_twin(int8, twin, cells, 0.1, twin.parent / "c.int8.onnx")
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("os.getloadavg", lambda: (0.0, 0.0, 0.0))
    from edgeq.runtime.backends import autotune
    from edgeq.runtime.backends.measured import Record, Timings

    def backend_times(model_path, infos, threads, options, create):  # type: ignore[no-untyped-def]
        # which INT8 backend auto picks is not under test: make it the same every time (ort-int8)
        t = {i.name: 10.0 if i.name == "ort-int8" else 50.0 for i in infos}
        return {n: Timings(v, v, v, 3) for n, v in t.items()}, []

    monkeypatch.setattr(autotune, "measure", backend_times)

    def times(refined: float, twin_ms: float):  # type: ignore[no-untyped-def]
        def t(v: float):  # type: ignore[no-untyped-def]
            return Timings(v, v * 0.99, v * 1.01, 7)

        return lambda backend, refiner: ({"refined": t(refined), "twin": t(twin_ms)}, {"int8_ms": 50.0}, [])

    monkeypatch.setattr(paths, "measure", times(100.0, 80.0))  # the twin is faster: fp32 alone runs
    with Runtime(f) as rt:
        assert rt.refine_mode.kind == "twin" and "running the fp32 twin; decisions exact" in rt.describe()
        assert "1.60x fp32 on this CPU (" in rt.path_note
    rec = Record({}, times(100.0, 80.0)(None, None)[0], "twin", extra={"int8_ms": 50.0})
    assert paths.path_note(rec, "", "this GPU (TensorRT)").startswith(
        "INT8 is 1.60x fp32 on this GPU (TensorRT)"
    )
    monkeypatch.setattr(paths, "measure", times(1.0, 1.0))  # not measured again: the cached choice holds
    with Runtime(f) as rt:
        assert rt.refine_mode.kind == "twin" and "cached" in rt.path_note, rt.path_note
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "remeasure")
    monkeypatch.setattr(paths, "measure", times(60.0, 80.0))  # refined INT8 faster
    with Runtime(f) as rt:
        assert rt.refine_mode.kind == "cells" and "running refined INT8" in rt.path_note
    monkeypatch.setattr(paths, "measure", times(60.0, 80.0))
    monkeypatch.setattr("os.getloadavg", lambda: (9.0, 9.0, 9.0))  # busy: used, not kept
    with Runtime(f) as rt:
        assert rt.refine_mode.kind == "cells" and "not cached" in rt.path_note
    with Runtime(f, refine="cells") as rt:  # a forced path is not measured
        assert rt.refine_mode.kind == "cells" and rt.path_note == ""
