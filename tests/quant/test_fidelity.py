"""Decision fidelity against independent references: hand-made Q volumes with a known regret and
margin, and an fp32 model against a copy shifted so that it must pick a known other action."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from edgeq.data import SynthSource
from edgeq.quant.fidelity import CompareOptions, compare, decision_stats, margin_of
from edgeq.quant.fidelity_stats import margin_table, wilson
from edgeq.runtime.digest import seal
from edgeq.runtime.onnx_meta import OUTPUT_NAME, read_spec
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.preprocess import Preprocessor

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _volume() -> np.ndarray:
    """(2 primitives, 16 rotations, 30, 30): grasp k=3 peaks at 1.0, push k=5 at 0.9, else <= 0.2."""
    q = np.zeros((2, 16, 30, 30), np.float32)
    q[:, :, 2, 2] = 0.2
    q[1, 3, 10, 10] = 1.0
    q[1, 3, 10, 11] = 0.99  # a neighbour of the best: the same decision, not a runner-up
    q[0, 5, 20, 4] = 0.9
    return q


def test_hand_made_pair_known_regret_and_margin() -> None:
    qa = _volume()
    qb = qa.copy()
    qb[0, 5, 20, 4] = 1.1  # B prefers A's runner-up
    s = decision_stats(qa, qb, (1, 3, 10, 10), (0, 5, 20, 4), radius=3.0)
    assert (s.top1, s.near, s.same_primitive, s.same_rotation) == (False, False, False, False)
    assert s.regret == pytest.approx(0.1)  # (1.0 - 0.9) / (1.0 - 0.0)
    assert s.margin == pytest.approx(0.1)  # runner-up is the push at 0.9, not the 0.99 neighbour
    assert s.abs_max == pytest.approx(0.2) and s.abs_sum == pytest.approx(0.2) and s.cells == qa.size
    # a one-pixel slip on the same slice is near, costs 0.01 and is the same rotation
    s = decision_stats(qa, qa, (1, 3, 10, 10), (1, 3, 10, 11), radius=3.0)
    assert (s.top1, s.near, s.same_rotation) == (False, True, True) and s.regret == pytest.approx(0.01)
    # rotation 15 vs 0 is one step (circular)
    s = decision_stats(qa, qa, (1, 0, 10, 10), (1, 15, 10, 10), radius=3.0)
    assert s.same_rotation and not s.near


def test_margin_counts_far_pixels_of_the_same_slice() -> None:
    q = _volume()
    q[1, 3, 25, 25] = 0.95  # same primitive and rotation, far away: another object
    assert margin_of(q, (1, 3, 10, 10), radius=3.0) == pytest.approx(0.05)
    assert margin_of(q, (1, 3, 10, 10), radius=30.0) == pytest.approx(0.1)  # too close to count


def test_wilson_interval_matches_newcombe_1998() -> None:
    # Newcombe, Stat. Med. 17:857 (1998), table I: 81/263 -> 0.2553-0.3662; 0/20 -> 0-0.1611
    lo, hi = wilson(81, 263)
    assert (round(lo, 4), round(hi, 4)) == (0.2553, 0.3662)
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and round(hi, 4) == 0.1611


def test_margin_table_bins_by_hand() -> None:
    m = np.array([0.001, 0.004, 0.004, 0.03, 0.2])
    rows = margin_table(m, np.array([0, 1, 0, 1, 1], bool), np.array([1, 1, 0, 1, 1], bool), np.zeros(5))
    got = {r["bin"]: (r["n"], r["top1"]) for r in rows if r["n"]}
    assert got == {"0-0.25%": (1, 0.0), "0.25-0.5%": (2, 0.5), "2-5%": (1, 1.0), ">= 5%": (1, 1.0)}


def _shifted(src: Path, dest: Path, shift: np.ndarray, scale: float = 1.0) -> Path:
    """Copy of ``src`` whose output is ``scale * q + shift[c]`` on channel c (push, grasp) of every map."""
    proto = onnx.load(str(src))
    last = [n for n in proto.graph.node if OUTPUT_NAME in n.output][0]
    last.output[list(last.output).index(OUTPUT_NAME)] = "q_raw"
    proto.graph.initializer.append(
        numpy_helper.from_array(shift.reshape(1, 2, 1, 1).astype(np.float32), "q_shift")
    )
    proto.graph.initializer.append(numpy_helper.from_array(np.array(scale, np.float32), "q_scale"))
    proto.graph.node.append(helper.make_node("Mul", ["q_raw", "q_scale"], ["q_scaled"], name="scale"))
    proto.graph.node.append(helper.make_node("Add", ["q_scaled", "q_shift"], [OUTPUT_NAME], name="shift"))
    seal(proto)  # a new model on purpose: its own weight digest (else it is refused as corrupted)
    onnx.save(proto, str(dest))
    return dest


def test_negated_copy_picks_the_worst_action(tmp_path: Path) -> None:
    """-Q's argmax is A's minimum: no agreement and a regret of the whole range, every time."""
    a = tmp_path / "a.onnx"  # a copy: compare caches its fp32 reference beside A, not in tests/fixtures
    shutil.copy(FIXTURES / "tiny-160.onnx", a)
    negated = _shifted(a, tmp_path / "neg.onnx", np.zeros(2), -1.0)
    rep = compare(a, negated, CompareOptions(images=2, data=SynthSource(2, seed=4)))
    assert rep.top1 == 0.0 and rep.regret_mean == pytest.approx(1.0, abs=1e-6)


def test_fp32_against_a_copy_that_must_flip(tmp_path: Path) -> None:
    """Raising the losing primitive's maps by more than the gap makes B pick A's best action of that
    primitive: the expected keys and regret come from A's own Q volume by a plain numpy argmax."""
    import onnxruntime as ort

    a = tmp_path / "a.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", a)
    spec, _ = read_spec(a)
    src = SynthSource(3, seed=11)
    pre, post = Preprocessor(spec), Postprocessor(spec)
    sess = ort.InferenceSession(str(a), providers=["CPUExecutionProvider"])
    qs = [post.full_q(post.unrotate(sess.run(None, {"heightmaps": pre(*src[i])})[0])) for i in range(3)]
    best_p = [int(np.unravel_index(np.argmax(q), q.shape)[0]) for q in qs]
    lose = 1 - best_p[0]
    if any(p != best_p[0] for p in best_p):
        pytest.skip("scenes disagree on the best primitive")
    shift = np.zeros(2)
    shift[lose] = 2.0 * max(float(q.max() - q.min()) for q in qs)  # far more than any gap
    b = _shifted(a, tmp_path / "b.onnx", shift)
    expected = []
    for q in qs:
        flat = int(np.argmax(q[lose]))
        k, r, c = np.unravel_index(flat, q[lose].shape)
        expected.append((float(q.max()) - float(q[lose, k, r, c])) / float(q.max() - q.min()))
    rep = compare(a, b, CompareOptions(images=3, data=src))
    assert rep.top1 == 0.0 and rep.same_primitive == 0.0 and rep.images == 3
    assert rep.regret_mean == pytest.approx(np.mean(expected), rel=1e-4, abs=1e-6)
    assert rep.regret_max == pytest.approx(max(expected), rel=1e-4, abs=1e-6)
    assert rep.backend_a == "ort-fp32" and rep.backend_b == "ort-fp32"
    assert sum(row["n"] for row in rep.by_margin) == 3
    if importlib.util.find_spec("openvino") is not None:
        ov = compare(
            a, b, CompareOptions(images=3, data=src, backend_b="openvino")
        )  # the same check on another backend
        assert ov.backend_b == "openvino" and ov.top1 == 0.0
        assert ov.regret_mean == pytest.approx(rep.regret_mean, rel=1e-3, abs=1e-5)


def test_cli_compare_writes_json_and_takes_backends(tmp_path: Path, run_cli) -> None:
    a = tmp_path / "a.onnx"  # a copy: compare caches its fp32 reference beside A, not in tests/fixtures
    shutil.copy(FIXTURES / "tiny-160.onnx", a)
    b = _shifted(a, tmp_path / "b.onnx", np.zeros(2))  # same function, another graph
    code, out, err = run_cli(
        [
            "compare",
            a,
            b,
            "--data",
            "synth",
            "--images",
            "2",
            "--backend-b",
            "ort-fp32",
            "--json",
            tmp_path / "r.json",
        ]
    )
    assert code == 0, err
    d = json.loads((tmp_path / "r.json").read_text())
    assert (
        d["top1"] == 1.0 and d["images"] == 2 and d["regret_max"] == 0.0 and "agreement by fp32 margin" in out
    )
    code, _, err = run_cli(["compare", a, b, "--data", "synth", "--images", "2", "--backend-b", "ort-int9"])
    assert code == 2 and "ort-int8" in err


def test_compare_refuses_different_contracts(fp32_model: Path, run_cli) -> None:
    from edgeq.export import export_onnx
    from edgeq.models.checkpoint import init_checkpoint

    other = export_onnx(
        init_checkpoint(fp32_model.parent / "s.pt", "fcn-80-3l"), fp32_model.parent / "s.onnx", parity_batch=1
    ).path
    code, _, err = run_cli(["compare", fp32_model, other, "--images", "2", "--data", "synth"])
    assert code == 2 and "differ in input_size (160 vs 80)" in err


# -- the report measures what runs: the deployed cells graph, references that match their digest ---
def _file_set_with_another_cells_graph(folder: Path) -> dict:
    """A deployed file set whose cells graph is cut from another network yet records this twin
    (the INT8 file's record names its sha256, the file sealed again): it opens like the right one,
    and its cells hold the other network's values."""
    from trt.cells_files import BLOCK, SPEC, chain_model, deploy

    from edgeq.fileio import file_sha256
    from edgeq.quant.cells_graph import write_cells_model

    files = deploy(folder, bound=0.5, cap=4, windows_mean=2.0)
    other = folder.parent / "other.onnx"
    onnx.save(chain_model(seed=1), str(other))
    geo = write_cells_model(other, files["cells"], SPEC.input_size, file_sha256(files["twin"]), block=BLOCK)
    proto = onnx.load(str(files["int8"]))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["refine"]["cells"]["sha256"] = file_sha256(files["cells"])
            e.value = json.dumps(info)
    seal(proto)
    onnx.save(proto, str(files["int8"]))
    return dict(files, geometry=geo)


def _random_tabletops(n: int):  # type: ignore[no-untyped-def]
    from trt.cells_files import SPEC

    from edgeq.data.policy_states import PolicyStates

    rng = np.random.default_rng(3)  # random tabletops of the chain's 24 x 24 heightmaps
    h, w = SPEC.heightmap_size
    colors = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    depths = (rng.random((n, h, w)) * 0.05).astype(np.float32)
    return PolicyStates(colors, depths, "random tabletops", {})


def _runtime_agreement(files: dict, src, n: int) -> int:  # type: ignore[no-untyped-def]
    """How many of the n states a Runtime on the file set (cells mode) decides as its fp32 twin."""
    from trt.cells_files import SPEC

    from edgeq.runtime import Runtime

    same = 0
    with Runtime(files["twin"], backend="ort-fp32") as ref, Runtime(
        files["int8"], backend="ort-int8", refine="cells", refine_backend="ort-fp32"
    ) as rt:
        for i in range(n):
            color, depth = src.check(i, SPEC.heightmap_size)
            same += rt.step(color, depth, previous=None).key() == ref.step(color, depth, previous=None).key()
    return same


def test_compare_cells_row_is_what_the_runtime_decides(tmp_path: Path) -> None:
    """With another network's cells graph beside the INT8 file, the report's cells row counts the
    decisions a Runtime on that file set makes (or both refuse the file set)."""

    from edgeq.errors import EdgeqError
    from edgeq.runtime import Runtime

    files = _file_set_with_another_cells_graph(tmp_path / "d")
    n = 12
    src = _random_tabletops(n)
    try:
        rep = compare(files["twin"], files["int8"], CompareOptions(images=n, data=src, refine="cells"))
    except EdgeqError as e:  # a file set refused as not one identity: the Runtime refuses it too
        with pytest.raises(EdgeqError):
            Runtime(files["int8"], backend="ort-int8", refine="cells", refine_backend="ort-fp32")
        assert "cells graph" in str(e)
        return
    assert rep.mode == "cells" and rep.images == n
    same = _runtime_agreement(files, src, n)
    assert rep.top1 == same / n
    assert same < n  # the other network's cells really decide otherwise: the twin's pass would not


def test_calibrate_cells_row_runs_the_graph_it_deploys(tmp_path: Path) -> None:
    """calibrate judges the cells row before the file set exists, on the cells graph it is about to
    put beside the INT8 file: with another network's graph there, the row counts what a Runtime on
    the deployed set decides (the file's own cells rule judged on the same states)."""
    from edgeq.quant.fidelity import ModesPlan, Reference, Side

    files = _file_set_with_another_cells_graph(tmp_path / "d")
    n = 12
    src = _random_tabletops(n)
    a, b = Side(files["twin"]), Side(files["int8"])
    try:
        plan = ModesPlan(cells_rule=(0.5, 4), cells=(files["cells"], files["geometry"]))
        reports, _ = Reference(a, src, list(range(n)), cache_dir=False).modes(b, "q", b.backend_name, plan)
    finally:
        a.close()
        b.close()
    assert reports["cells"].top1 == _runtime_agreement(files, src, n) / n < 1.0


def test_a_negated_reference_cache_is_made_again(tmp_path: Path) -> None:
    """compare keeps A's outputs beside A; outputs negated in that file (key kept) do not match its
    digest, so the reference is computed again and the report is the one made without a cache."""
    a = tmp_path / "a.onnx"
    shutil.copy(FIXTURES / "tiny-160.onnx", a)
    b = _shifted(a, tmp_path / "b.onnx", np.zeros(2))  # the same function: every decision agrees
    fresh = compare(a, b, CompareOptions(images=2, data=SynthSource(2, seed=4)))
    assert fresh.top1 == 1.0
    (cache,) = (tmp_path / "policy-states").glob("a-*-reference-*.npz")
    with np.load(cache) as z:
        kept = {k: z[k] for k in z.files}
    np.savez_compressed(cache, **dict(kept, outputs=-kept["outputs"]))
    again = compare(a, b, CompareOptions(images=2, data=SynthSource(2, seed=4)))
    assert again.top1 == fresh.top1 and again.regret_max == fresh.regret_max
    with np.load(cache) as z:  # made again, with the true outputs
        assert np.array_equal(z["outputs"], kept["outputs"])
