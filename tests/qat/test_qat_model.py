"""QAT network: BN folding, QDQ export parity in ONNX Runtime / OpenVINO, and short fine-tuning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from edgeq.errors import EdgeqError
from edgeq.qat.export import export_qdq_onnx
from edgeq.qat.finetune import QATConfig, finetune, prepare
from edgeq.qat.model import QATNet
from edgeq.runtime.onnx_meta import read_spec
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.preprocess import Preprocessor


def _batch(spec, scene) -> torch.Tensor:
    return torch.from_numpy(Preprocessor(spec)(*scene))


def _calibrated(model, spec, scenes, **kw) -> QATNet:
    return prepare(model, spec, scenes, QATConfig(calib_images=len(scenes), **kw))


def test_folding_keeps_the_float_function(tiny_fcn, tiny_spec, tiny_scenes) -> None:
    import torch.nn.functional as F

    net = QATNet.from_model(tiny_fcn)
    x = _batch(tiny_spec, tiny_scenes[0])
    y = x
    with torch.no_grad():  # the folded float weights alone reproduce Conv-BN-ReLU
        for layer in net.layers:
            y = F.conv2d(y, layer.weight, layer.bias, layer.stride, layer.padding)
            y = F.relu(y) if layer.relu else y
        assert torch.allclose(y, tiny_fcn(x), atol=1e-5)
    assert [q.observing for q in net.quantizers()] == [True] * 3
    assert net.layers[-1].act_quant is None  # head in float by default


def test_non_fcn_model_is_refused() -> None:
    with pytest.raises(EdgeqError, match="FCN family"):
        QATNet.from_model(torch.nn.Sequential(torch.nn.Conv2d(4, 2, 1)))


@pytest.mark.parametrize("act_dtype", ["int8", "uint8"])
def test_qdq_onnx_matches_fake_quant_model_in_onnxruntime(tiny_fcn, tiny_spec, tiny_scenes, tmp_path, act_dtype) -> None:
    import onnxruntime as ort

    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype=act_dtype)
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {"source_sha256": "x"})
    spec, info = read_spec(path)
    assert spec == tiny_spec and info["precision"] == "int8-qdq" and info["quantization"] == "qat"
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    kinds = [n.op_type for n in __import__("onnx").load(str(path)).graph.node]
    assert kinds.count("QuantizeLinear") == 6 and kinds.count("DequantizeLinear") == 6  # 3 convs x (x, w)
    post = Postprocessor(tiny_spec)
    for scene in tiny_scenes:
        x = _batch(tiny_spec, scene)
        with torch.no_grad():
            ref = net(x).numpy()
        got = sess.run(None, {"heightmaps": x.numpy()})[0]
        span = float(ref.max() - ref.min())
        # equal but for rare one-step rounding flips where float sums differ in the last bit
        assert np.abs(got - ref).max() < 0.03 * span
        assert np.abs(got - ref).mean() < 1e-3 * span
        a_ref, coarse_ref = post.decide(ref, scene[1])
        a_got, _ = post.decide(got, scene[1])
        if a_got.key() != a_ref.key():  # a near-tie: the other choice must be as good
            q_ref = post.full_q(coarse_ref)
            p, k, r, c = a_got.key()
            assert q_ref[p, k, r, c] >= a_ref.q - 2 * np.abs(got - ref).max()


def test_qdq_onnx_runs_in_openvino(tiny_fcn, tiny_spec, tiny_scenes, tmp_path) -> None:
    ov = pytest.importorskip("openvino")
    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes)
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {})
    compiled = ov.Core().compile_model(str(path), "CPU")
    x = _batch(tiny_spec, tiny_scenes[1])
    with torch.no_grad():
        ref = net(x).numpy()
    got = compiled(x.numpy())[0]
    span = float(ref.max() - ref.min())
    assert got.shape == ref.shape
    assert np.abs(got - ref).mean() < 5e-3 * span


def test_short_qat_reduces_the_trainers_loss_on_a_fixed_batch(tiny_fcn, tiny_spec, tiny_scenes) -> None:
    from edgeq.qat.data import SimTransition, transition_loss

    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes)
    moves = [SimTransition(0, (1, 3, 30, 30), 1.0, 1.0), SimTransition(1, (0, 5, 20, 40), 0.5, 0.75),
             SimTransition(2, (1, 12, 44, 18), 0.0, 0.2), SimTransition(3, (0, 0, 32, 32), 0.5, 0.5)]
    pre, post = Preprocessor(tiny_spec), Postprocessor(tiny_spec)
    with torch.no_grad():
        before = float(transition_loss(net, pre, post, tiny_scenes, moves))
    losses = finetune(net, tiny_fcn, tiny_spec, QATConfig(steps=12, lr=1e-3, batch=4), tiny_scenes, moves)
    with torch.no_grad():
        after = float(transition_loss(net, pre, post, tiny_scenes, moves))
    assert losses[0] == pytest.approx(before, rel=1e-5)
    assert after < 0.5 * before
    # the gradient reached the quantized weights through the straight-through estimator
    assert not torch.equal(net.layers[0].weight, QATNet.from_model(tiny_fcn).layers[0].weight)


def test_qat_config_refuses_bad_values() -> None:
    with pytest.raises(EdgeqError, match="steps 0"):
        QATConfig(steps=0)
    with pytest.raises(EdgeqError, match="observer 'median'"):
        QATConfig(observer="median")


def test_decision_volume_is_the_runtimes_argmax(tiny_fcn, tiny_spec, tiny_scenes) -> None:
    """Reference: the runtime's numpy/OpenCV un-rotation and candidate rows/columns."""
    from edgeq.qat.decision import DecisionVolume

    post = Postprocessor(tiny_spec)
    vol = DecisionVolume(post)
    with torch.no_grad():
        out = tiny_fcn(_batch(tiny_spec, tiny_scenes[0]))
    got = vol(out).numpy()
    coarse = post.unrotate(out.numpy())
    ref = np.matmul(np.matmul(post.Ay_c, coarse), post.AxT_c)
    assert got.shape == ref.shape and np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()
    p, k, i, j = np.unravel_index(int(np.argmax(got)), got.shape)
    key, _ = post.best(coarse)
    assert key == (p, k, int(post.rows[i]), int(post.cols[j]))


def test_margin_loss_by_hand() -> None:
    from edgeq.qat.decision import margin_loss

    t = torch.tensor([1.0, 0.8, 0.0])
    # teacher's best is cell 0; cell 1 overtakes it in the student: relu(1.0 - 0.9 + 0.5 * 0.2) = 0.2,
    # cell 2 stays below by more than half the teacher's gap: relu(0 - 0.9 + 0.5) = 0
    assert float(margin_loss(torch.tensor([0.9, 1.0, 0.0]), t, keep=0.5, top=2)) == pytest.approx(0.1)
    assert float(margin_loss(t.clone(), t, keep=0.5)) == 0.0


def test_short_distillation_with_margin_reduces_its_loss(tiny_fcn, tiny_spec, tiny_scenes) -> None:
    from edgeq.qat.data import distill_loss
    from edgeq.qat.decision import DecisionVolume

    cfg = QATConfig(steps=12, lr=1e-5, margin_weight=1.0, distill_beta=0.01, calib_images=4)
    net = prepare(tiny_fcn, tiny_spec, tiny_scenes, cfg)
    vol = DecisionVolume(Postprocessor(tiny_spec))
    xs = [_batch(tiny_spec, s) for s in tiny_scenes]

    def total() -> float:
        with torch.no_grad():
            return sum(float(distill_loss(net, tiny_fcn, x, 0.01, vol, 1.0)) for x in xs)

    before = total()
    losses = finetune(net, tiny_fcn, tiny_spec, cfg, tiny_scenes)
    assert len(losses) == 12 and np.isfinite(total()) and np.isfinite(before)
    # the objective it optimises falls over the steps (a single before/after total on 4 scenes is
    # too noisy a measure at this learning rate: the activation ranges move with the weights)
    assert np.mean(losses[-4:]) < np.mean(losses[:4])
