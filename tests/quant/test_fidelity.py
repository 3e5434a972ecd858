"""Decision fidelity against hand-worked cases: a model against itself, doubled, negated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from edgeq.data import SynthSource
from edgeq.quant import head_nodes
from edgeq.quant.fidelity import compare, full_q
from edgeq.runtime.digest import seal
from edgeq.runtime.onnx_meta import read_spec
from edgeq.runtime.postprocess import Postprocessor


def _scaled(src: Path, dest: Path, s: float) -> Path:
    """Copy of ``src`` whose final 1x1 conv (weights and bias) is multiplied by ``s``: Q_B = s * Q_A."""
    proto = onnx.load(str(src))
    (head,) = [n for n in proto.graph.node if n.name in head_nodes(proto)]
    for t in proto.graph.initializer:
        if t.name in head.input[1:]:
            t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t) * np.float32(s), t.name))
    seal(proto)  # a new model on purpose: its own weight digest (else it is refused as corrupted)
    onnx.save(proto, str(dest))
    return dest


def test_same_model_agrees_perfectly(fp32_model: Path) -> None:
    r = compare(fp32_model, fp32_model, SynthSource(2, seed=4), 2, seed=0)
    assert (r.top1, r.near, r.same_primitive) == (1.0, 1.0, 1.0)
    assert r.regret_max == 0.0 and r.q_abs_max == 0.0 and r.images == 2


def test_doubled_and_negated_q(fp32_model: Path, tmp_path: Path) -> None:
    src = SynthSource(2, seed=4)
    doubled = compare(fp32_model, _scaled(fp32_model, tmp_path / "x2.onnx", 2.0), src, 2, seed=0)
    # 2*Q has the same argmax: full agreement, no regret; |2Q - Q| = |Q|
    assert (doubled.top1, doubled.regret_max) == (1.0, 0.0)
    spec, _ = read_spec(fp32_model)
    post = Postprocessor(spec)
    import onnxruntime as ort

    from edgeq.runtime.preprocess import Preprocessor

    sess = ort.InferenceSession(str(fp32_model), providers=["CPUExecutionProvider"])
    qmax = 0.0
    for i in src.draw(2, seed=0):
        color, depth = src[i]
        coarse = post.unrotate(sess.run(None, {"heightmaps": Preprocessor(spec)(color, depth)})[0])
        q = post.full_q(coarse)  # the runtime's own upsampling, independent of fidelity.full_q
        assert np.abs(full_q(post, coarse) - q).max() <= 1e-6 * np.abs(q).max()
        qmax = max(qmax, float(np.abs(q).max()))
    assert doubled.q_abs_max == pytest.approx(qmax, rel=1e-5)
    # -Q picks A's worst action: regret is exactly the whole range, every time
    negated = compare(fp32_model, _scaled(fp32_model, tmp_path / "neg.onnx", -1.0), src, 2, seed=0)
    assert negated.top1 == 0.0 and negated.regret_mean == pytest.approx(1.0, abs=1e-6)


def test_cli_compare_writes_json(fp32_model: Path, tmp_path: Path, run_cli) -> None:
    code, out, err = run_cli(["compare", fp32_model, fp32_model, "--images", "2", "--json", tmp_path / "r.json"])
    assert code == 0, err
    d = json.loads((tmp_path / "r.json").read_text())
    assert d["top1"] == 1.0 and d["images"] == 2 and "top-1 action agreement 100.0%" in out


def test_compare_refuses_different_contracts(fp32_model: Path, tmp_path: Path, run_cli) -> None:
    from edgeq.export import export_onnx
    from edgeq.models.checkpoint import init_checkpoint

    other = export_onnx(init_checkpoint(tmp_path / "s.pt", "fcn-80-3l"), tmp_path / "s.onnx", parity_batch=1).path
    code, _, err = run_cli(["compare", fp32_model, other, "--images", "2"])
    assert code == 2 and "differ in input_size (160 vs 80)" in err
