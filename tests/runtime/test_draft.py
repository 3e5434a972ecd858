"""The draft mode: a cheaper network proposes, the policy's own float cells decide.

A draft file is made as a user makes one (``edgeq.quant.ptq.calibrate_draft``: the rules fitted on
held-out states, the draft's Q against the policy's fp32 Q) from a policy and a draft of the same
geometry (the shipped trained policy's copy with perturbed weights, and a network of another
architecture). Checked against independent references:

- ``Runtime(policy, refine="draft")`` opens ``<policy>.draft.onnx`` beside the policy and decides
  like the policy's own torch forward pass (VPG's conventions, :func:`vpg_reference_q`) on every
  rendered tabletop whose pixel gap in the draft's own maps (brute force over the draft's full Q
  volume) lies within the file's bound and whose rotation is among the cap best by the draft's
  score; with a bound wider than any Q span (and every rotation) on every scene.
  Compared with the margin helper at the cells graph's parity bound (1e-4 of the Q range, the
  exporter's; tests/runtime/test_cells.py) plus fp32 rounding.
- A hand-built scene with one block: the policy's decision wins by a margin; the draft mode
  decides it.
- What is refused, in one line: no draft beside the policy, a draft beside another policy, a
  draft of other heightmaps, refine=draft on a file that is not a draft.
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

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

EPS32 = float(np.finfo(np.float32).eps)
TWIN_ON = "ort-fp32"  # the float side on one backend: no measured choice decides a compared Q


def error_of(q: np.ndarray) -> float:
    """The cells graph's parity bound against a full pass (1e-4 of the Q range) plus 4 x 8 ulp of
    the largest |Q| for the bilinear maps' orders of summation (tests/runtime/test_cells.py)."""
    return 1e-4 * max(1.0, float(np.ptp(q))) + 32 * EPS32 * max(1.0, float(np.abs(q).max()))


def _net(arch: str, seed: int):  # type: ignore[no-untyped-def]
    from conftest_runtime import zoo_net

    return zoo_net(arch, seed)


SHIPPED = Path(__file__).parents[2] / "edgeq" / "zoo" / "fcn-160-4l.pt"


@pytest.fixture(scope="module")
def files(tmp_path_factory):  # type: ignore[no-untyped-def]
    """(spec, policy torch module, policy.onnx, the draft file made by calibrate_draft, its raw
    export). The policy is the shipped trained one (its best actions lie on blocks, with margins);
    the draft is its copy with every tensor off by 5 % of its spread."""
    from edgeq.export.onnx_export import export_module
    from edgeq.models import checkpoint
    from edgeq.quant.ptq import CalibrationOptions, calibrate

    folder = tmp_path_factory.mktemp("draft")
    ckpt = checkpoint.load(SHIPPED)
    spec, policy = ckpt.spec, ckpt.build_model()
    draft = ckpt.build_model()
    torch.manual_seed(0)
    with torch.no_grad():
        for p in draft.parameters():
            p.add_(0.05 * p.std() * torch.randn_like(p))
    p_path = export_module(policy, spec, folder / "pol.onnx").path
    (folder / "raw").mkdir()
    raw = export_module(draft.eval(), spec, folder / "raw" / "d.onnx").path
    options = CalibrationOptions(images=1, heldout=24, seed=0, draft=str(raw))
    made = calibrate(p_path, data="synth", options=options).path
    return spec, policy, p_path, made, raw


def test_calibrate_writes_the_draft_beside_the_policy(files) -> None:  # type: ignore[no-untyped-def]
    from edgeq.runtime.onnx_meta import read_spec
    from edgeq.runtime.refine import RefineRecord

    spec, _, policy, made, raw = files
    assert made == policy.with_name("pol.draft.onnx")
    _, info = read_spec(made)
    rec = RefineRecord.from_dict(info["refine"], "x", spec.num_rotations)
    assert rec.draft and rec.float_model == policy.name and rec.float_sha256 == file_sha256(policy)
    assert rec.cells is not None and rec.cells.states == 24 and rec.default_word == "cells"
    assert info["draft"]["made_from_sha256"] == file_sha256(raw)
    assert info["fidelity"]["mode"] == "draft alone" and "draft" in info["fidelity_refined"]
    from edgeq.quant.reference_cache import bound_note

    fitted = info["draft"]["heldout_states"]  # what compare says of the states it judges on
    assert bound_note(info, fitted) == "the file's refine bound WAS fitted on these states"
    other = dict(fitted, digest="0" * 64, seed=-1)
    assert bound_note(info, other) == "the file's refine bound was not fitted on these states (other scenes)"


def test_draft_decides_like_the_policy_where_its_bound_covers(files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from conftest_runtime import tabletop_scenes, vpg_reference_q

    from edgeq.runtime import Runtime

    spec, policy, p_path, made, _ = files
    scenes = tabletop_scenes(spec, 10, seed=11)
    covered = decided = 0
    with Runtime(p_path, backend="ort-fp32", refine="draft", refine_backend=TWIN_ON) as rt, Runtime(
        made, backend="ort-fp32", refine=0
    ) as alone:
        assert rt.model_path == made and rt.refine_mode.label == "draft"
        assert "draft best" in rt.describe() and alone.refine_mode.label == "draft alone"
        bound = rt.refine_mode.bound
        for color, depth in scenes:
            q = vpg_reference_q(policy, spec, color, depth)
            want = tuple(int(v) for v in np.unravel_index(int(np.argmax(q)), q.shape))
            got = rt.step(color, depth, previous=None)
            alone.step(color, depth, previous=None)
            qd = alone.last_q  # the draft's own full Q volume
            per_rotation = qd.max(axis=(0, 2, 3))
            rank = int((per_rotation > per_rotation[want[1]]).sum())  # the rule looks at the cap best
            if float(qd.max() - qd[want]) <= bound and rank < rt.refine_mode.cap:
                covered += 1
                decided += assert_same_or_tied(got.key(), q, error_of(q))
        assert rt.refine_stats()["float_work_mean"] < spec.num_rotations
    assert covered >= 5 and decided >= 3


def _rebound(made: Path, dest: Path, bound: float) -> Path:
    """The draft file with another cells bound (metadata rewritten and resealed, as calibrate seals)."""
    from edgeq.runtime.digest import seal

    proto = onnx.load(str(made))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["refine"]["cells"]["bound"] = bound
            info["refine"]["cells"]["cap"] = 16
            e.value = json.dumps(info)
    seal(proto)
    onnx.save(proto, str(dest))
    return dest


def test_a_bound_wider_than_every_span_gives_the_policys_decision(files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from conftest_runtime import tabletop_scenes, vpg_reference_q

    from edgeq.runtime import Runtime

    spec, policy, p_path, made, _ = files
    folder = tmp_path / "wide"
    folder.mkdir()
    for f in (p_path, p_path.with_name("pol.cells.onnx")):
        shutil.copy(f, folder / f.name)
    wide = _rebound(made, folder / made.name, 1e3)
    decided = 0
    with Runtime(folder / p_path.name, backend="ort-fp32", refine="draft", refine_backend=TWIN_ON) as rt:
        assert rt.model_path == wide
        for color, depth in tabletop_scenes(spec, 6, seed=12):
            q = vpg_reference_q(policy, spec, color, depth)
            decided += assert_same_or_tied(rt.step(color, depth, previous=None).key(), q, error_of(q))
    assert decided >= 3


def test_a_hand_built_one_block_scene(files) -> None:  # type: ignore[no-untyped-def]
    from conftest_runtime import vpg_reference_q

    from edgeq.runtime import Runtime

    spec, policy, p_path, _, _ = files
    h, w = spec.heightmap_size
    color = np.full((h, w, 3), 40, dtype=np.uint8)
    depth = np.zeros((h, w), dtype=np.float32)
    r, c = int(0.37 * h), int(0.61 * w)  # off centre: no mirror ties
    depth[r : r + 12, c : c + 9] = 0.05 + 0.0004 * np.arange(9, dtype=np.float32)[None, :]
    color[r : r + 12, c : c + 9] = (200, 60, 30)
    q = vpg_reference_q(policy, spec, color, depth)
    want = tuple(int(v) for v in np.unravel_index(int(np.argmax(q)), q.shape))
    with Runtime(p_path, backend="ort-fp32", refine="draft", refine_backend=TWIN_ON) as rt, Runtime(
        rt.model_path, backend="ort-fp32", refine=0
    ) as alone:
        got = rt.step(color, depth, previous=None).key()
        alone.step(color, depth, previous=None)
        qd, mode = alone.last_q, rt.refine_mode
        per_rotation = qd.max(axis=(0, 2, 3))
        rank = int((per_rotation > per_rotation[want[1]]).sum())
        # the rule's promise holds where the draft's gap is within the bound, with room for rounding
        assert float(qd.max() - qd[want]) + error_of(qd) <= mode.bound and rank < mode.cap
        assert_same_decision(got, q, error_of(q))


def test_a_draft_of_another_architecture(files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.export.onnx_export import export_module
    from edgeq.models import default_spec
    from edgeq.quant.ptq import CalibrationOptions, calibrate_draft
    from edgeq.runtime import Runtime

    spec, _, p_path, _, _ = files
    folder = tmp_path / "arch"
    folder.mkdir()
    policy = folder / p_path.name
    shutil.copy(p_path, policy)
    other = export_module(_net("fcn-160-5l", 4), default_spec("fcn-160-5l"), tmp_path / "d5.onnx").path
    options = CalibrationOptions(images=1, heldout=4, draft=str(other))
    made = calibrate_draft(policy, data="synth", options=options).path
    with Runtime(policy, backend="ort-fp32", refine="draft", refine_backend=TWIN_ON) as rt:
        assert rt.model_path == made and rt.spec.arch == "fcn-160-5l" and rt.refine_mode.draft
        assert rt.refiner.twin is not None and rt.refiner.twin.spec.arch == "fcn-160-4l"


def test_what_is_refused_in_one_line(files, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.export.onnx_export import export_module
    from edgeq.models import default_spec
    from edgeq.quant.ptq import CalibrationOptions, calibrate_draft
    from edgeq.runtime import Runtime

    spec, _, p_path, made, raw = files
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(p_path, alone / p_path.name)
    with pytest.raises(
        EdgeqError, match=r"runs the draft 'pol.draft.onnx' beside 'pol.onnx', and there is none"
    ):
        Runtime(alone / p_path.name, backend="ort-fp32", refine="draft")
    with pytest.raises(EdgeqError, match="is not one"):  # the policy's own file, opened as itself
        from edgeq.runtime.refine import ModelFile, Request, resolve

        resolve(Request("draft"), None, ModelFile("pol.onnx", 16))
    other = tmp_path / "other"  # the draft beside another policy of the same name
    other.mkdir()
    shutil.copy(made, other / made.name)
    export_module(_net("fcn-160-4l", 7), spec, other / p_path.name)
    shutil.copy(p_path.with_name("pol.cells.onnx"), other / "pol.cells.onnx")
    with pytest.raises(EdgeqError, match="float twin 'pol.onnx' is not the one"):
        Runtime(other / p_path.name, backend="ort-fp32", refine="draft")
    bigger = export_module(_net("fcn-80-3l", 3), default_spec("fcn-80-3l"), tmp_path / "small.onnx").path
    with pytest.raises(EdgeqError, match="takes other heightmaps"):
        calibrate_draft(p_path, "synth", CalibrationOptions(images=1, heldout=4, draft=str(bigger)))
    with pytest.raises(EdgeqError, match=r"is the policy '.*pol.onnx' itself"):
        calibrate_draft(p_path, "synth", CalibrationOptions(images=1, heldout=4, draft=str(p_path)))
    with pytest.raises(EdgeqError, match="give auto"):
        calibrate_draft(p_path, "synth", CalibrationOptions(images=1, heldout=4, refine=0, draft=str(raw)))


def _int8_beside(policy: Path, spec, dest: Path) -> Path:  # type: ignore[no-untyped-def]
    """An INT8 copy of the policy naming it as its float twin, with a cells rule (the draft's
    cells graph, cut from the same policy), sealed as calibrate seals."""
    from conftest_runtime import quantize_qdq, tabletop_scenes

    from edgeq.runtime.digest import seal

    int8 = quantize_qdq(policy, dest, spec, tabletop_scenes(spec, 3, seed=2))
    cells = policy.with_name("pol.cells.onnx")
    proto = onnx.load(str(int8))
    for e in proto.metadata_props:
        if e.key == "edgeq.info":
            info = json.loads(e.value)
            info["refine"] = {
                "float_model": policy.name,
                "float_sha256": file_sha256(policy),
                "default": "cells",
                "cells": {"model": cells.name, "sha256": file_sha256(cells), "bound": 0.05, "cap": 4},
            }
            e.value = json.dumps(info)
    seal(proto)
    onnx.save(proto, str(int8))
    return int8


def test_the_measured_path_choice_includes_the_draft(files, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from conftest_runtime import tabletop_scenes

    from edgeq.runtime import Runtime
    from edgeq.runtime.backends import autotune
    from edgeq.runtime.backends.measured import Timings
    from edgeq.runtime.refine import refiner as paths

    spec, _, p_path, made, _ = files
    int8 = _int8_beside(p_path, spec, p_path.with_name("pol.int8.onnx"))
    monkeypatch.setenv("EDGEQ_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("os.getloadavg", lambda: (0.0, 0.0, 0.0))

    def backend_times(model_path, infos, threads, options, create):  # type: ignore[no-untyped-def]
        # which backend auto opens is not under test: ONNX Runtime every time
        return {
            i.name: Timings(*((10.0,) * 3 if i.name.startswith("ort-") else (50.0,) * 3), 3) for i in infos
        }, []

    monkeypatch.setattr(autotune, "measure", backend_times)

    def times(refined: float, twin_ms: float, draft: float):  # type: ignore[no-untyped-def]
        def t(v: float):  # type: ignore[no-untyped-def]
            return Timings(v, v * 0.99, v * 1.01, 7)

        def measure(backend, refiner, proposer=None):  # type: ignore[no-untyped-def]
            assert proposer is not None and proposer.path == made  # the draft beside is a candidate
            return {"refined": t(refined), "twin": t(twin_ms), "draft": t(draft)}, {"int8_ms": 50.0}, []

        return measure

    monkeypatch.setattr(paths, "measure", times(100.0, 160.0, 60.0))  # the draft is the fastest
    with Runtime(int8) as rt:
        assert rt.model_path == made and rt.refine_mode.label == "draft"
        assert "running the draft; decisions exact" in rt.path_note and rt.spec.arch == spec.arch
        color, depth = tabletop_scenes(spec, 1, seed=9)[0]
        rt.step(color, depth)
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "remeasure")
    monkeypatch.setattr(paths, "measure", times(60.0, 160.0, 100.0))  # refined INT8 the fastest
    with Runtime(int8) as rt:
        assert rt.model_path == int8 and rt.refine_mode.label == "cells" and "draft 100.0 ms" in rt.path_note
    stale = tmp_path / "stale"  # beside it a file of the draft's name that is no draft: not fatal
    stale.mkdir()
    for f in (p_path, p_path.with_name("pol.cells.onnx"), int8):
        shutil.copy(f, stale / f.name)
    shutil.copy(files[4], stale / made.name)

    def two_paths(backend, refiner, proposer=None):  # type: ignore[no-untyped-def]
        assert proposer is None
        t = Timings(60.0, 59.4, 60.6, 7)
        return {"refined": t, "twin": Timings(160.0, 158.4, 161.6, 7)}, {"int8_ms": 50.0}, []

    monkeypatch.setattr(paths, "measure", two_paths)
    with Runtime(stale / int8.name) as rt:
        assert rt.refine_mode.label == "cells" and "running refined INT8" in rt.path_note
        assert (
            "the draft 'pol.draft.onnx' beside it is not a candidate: 'pol.draft.onnx' is not a draft file"
            in (rt.path_note)
        )


def test_an_int8_draft(files, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A draft may be INT8 itself: its bound is then fitted against the policy's fp32 directly, and
    the Runtime runs it on an INT8 backend, the policy's float cells deciding."""
    from conftest_runtime import quantize_qdq, tabletop_scenes, vpg_reference_q

    from edgeq.quant.ptq import CalibrationOptions, calibrate_draft
    from edgeq.runtime import Runtime
    from edgeq.runtime.digest import seal

    spec, policy, p_path, _, raw = files
    folder = tmp_path / "int8"
    folder.mkdir()
    shutil.copy(p_path, folder / p_path.name)
    q = quantize_qdq(raw, tmp_path / "d.int8.onnx", spec, tabletop_scenes(spec, 3, seed=4))
    proto = onnx.load(str(q))
    seal(proto)
    onnx.save(proto, str(q))
    options = CalibrationOptions(images=1, heldout=4, draft=str(q))
    made = calibrate_draft(folder / p_path.name, "synth", options).path
    with Runtime(folder / p_path.name, refine="draft", refine_backend=TWIN_ON) as rt:
        assert rt.model_path == made and rt.backend.name in ("ort-int8", "openvino")
        assert rt.refine_mode.label == "draft" and rt.path_note == ""  # forced: not measured
        for color, depth in tabletop_scenes(spec, 2, seed=13):
            q_ref = vpg_reference_q(policy, spec, color, depth)
            got = rt.step(color, depth, previous=None)
            assert np.isfinite(got.q) and got.primitive in ("push", "grasp")
            if rt.last_refined.float_work >= spec.num_rotations:  # every cell re-scored: fp32's decision
                assert_same_or_tied(got.key(), q_ref, error_of(q_ref))
    from edgeq.runtime.refine import refiner as paths

    seen = []
    choose = paths.choose_path
    monkeypatch.setattr(paths, "choose_path", lambda *a: (seen.append(a[3]), choose(*a))[1])
    monkeypatch.setenv("EDGEQ_AUTOTUNE", "off")
    with Runtime(made, refine_backend=TWIN_ON) as rt:  # auto on the draft file itself
        assert rt.model_path == made and rt.refine_mode.label == "draft"
    assert seen == [None]  # the draft's own file is no third candidate of itself
