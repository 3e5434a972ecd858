"""QAT network: BN folding, QDQ export parity in ONNX Runtime / OpenVINO, and short fine-tuning."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from decisions import assert_in_best_set
from sessions import openvino_compiled, ort_session, run_first_output

from edgeq.errors import EdgeqError
from edgeq.qat.export import export_qdq_onnx
from edgeq.qat.finetune import QATConfig, TuneData, finetune, prepare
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


# Parity of the exported QDQ file with the fake-quant torch model, and why it depends on the CPU.
#
# Exact int8 arithmetic makes ONNX Runtime / OpenVINO compute the fake-quant model's numbers up to
# rounding flips: a value within float32 error of a half step rounds to the neighbouring level in
# one implementation and not the other. flip_bound() below is what one such flip of one activation at
# the last quantized conv's input can move an output: one step s times the largest |weight| it meets
# on each path to the output (the float layers after it summed in L1). The tests allow two
# coincident flips (max) and flips on at most 1 % of the outputs (mean). Measured on an AVX2 CPU
# (AMD EPYC Zen 3), 7-bit weights: max 0.15-0.19 % of the span against a bound of 0.68-1.4 %.
#
# The arithmetic is exact only where the CPU sums int8 products into int32 (VNNI, AMX, ARM
# dot product). Without VNNI (AVX2, AVX-512BW), u8 x s8 products are summed in neighbour pairs into
# a saturating int16 (VPMADDUBSW): 255 * 127 * 2 = 64770 > 32767 clips, so 8-bit weights give
# errors of 4-10 % of the span on ONNX Runtime (uint8) and OpenVINO, 26 % on OpenVINO with int8
# activations (run as u8 + 128); 7-bit weights [-64, 64] cannot (255 * 64 * 2 = 32640). So the
# ISA-independent tests below use 7-bit weights (what `edgeq calibrate` writes by default), and
# the 8-bit ones run where the CPU has int32 sums, or check the saturation model where it has not.

SEVEN_BIT = (-64, 64)
MAX_FLIPS, FLIP_SHARE = 2, 0.01


@pytest.fixture
def seven_bit_weights(monkeypatch: pytest.MonkeyPatch) -> None:
    import edgeq.qat.fakequant as fq

    monkeypatch.setattr(fq, "WEIGHT_RANGE", SEVEN_BIT)  # weight_scales / quantize_weight read it per call


def flip_bound(net: QATNet) -> float:
    """Largest output change from one one-step flip of one input activation of the last quantized conv."""
    layers = net.layers
    last = max(i for i, layer in enumerate(layers) if layer.quantize)
    step, _ = layers[last].act_quant.qparams()
    w = layers[last].quantized_weight().detach().abs()
    d = step * w.reshape(w.shape[0], -1).amax(
        1
    )  # per channel after the last quantized conv (ReLU: 1-Lipschitz)
    for layer in layers[last + 1 :]:  # float layers: L1 over their inputs
        d = (layer.weight.detach().abs().sum((2, 3)) * d).sum(1)
    return float(d.max())


def _assert_parity(net: QATNet, spec, scenes, run) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    bound = flip_bound(net)
    for scene in scenes:
        x = _batch(spec, scene)
        with torch.no_grad():
            ref = net(x).numpy()
        got = run(x.numpy())
        assert got.shape == ref.shape
        err = np.abs(got - ref)
        assert err.max() <= MAX_FLIPS * bound, (
            f"max |error| {err.max():.4g} > {MAX_FLIPS} flips of {bound:.4g}"
        )
        assert err.mean() <= FLIP_SHARE * MAX_FLIPS * bound, f"mean |error| {err.mean():.4g}"
        _, coarse_ref = post.decide(ref, scene[1])
        a_got, _ = post.decide(got, scene[1])
        # a tiny random net's maps are flat: the decision may be any action within the error
        assert_in_best_set(a_got.key(), post.full_q(coarse_ref), float(err.max()))


def _ort(path):  # type: ignore[no-untyped-def]
    return run_first_output(ort_session(path))


def _openvino(path):  # type: ignore[no-untyped-def]
    return run_first_output(openvino_compiled(path))


@pytest.mark.parametrize("act_dtype", ["int8", "uint8"])
def test_qdq_onnx_matches_fake_quant_model_in_onnxruntime(
    seven_bit_weights,
    tiny_fcn,
    tiny_spec,
    tiny_scenes,  # type: ignore[no-untyped-def]
    tmp_path,
    act_dtype,
) -> None:
    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype=act_dtype)
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {"source_sha256": "x"})
    spec, info = read_spec(path)
    assert spec == tiny_spec and info["precision"] == "int8-qdq" and info["quantization"] == "qat"
    kinds = [n.op_type for n in __import__("onnx").load(str(path)).graph.node]
    assert kinds.count("QuantizeLinear") == 6 and kinds.count("DequantizeLinear") == 6  # 3 convs x (x, w)
    _assert_parity(net, tiny_spec, tiny_scenes, _ort(path))


@pytest.mark.parametrize("act_dtype", ["int8", "uint8"])
def test_qdq_onnx_runs_in_openvino(
    seven_bit_weights, tiny_fcn, tiny_spec, tiny_scenes, tmp_path, act_dtype
) -> None:  # type: ignore[no-untyped-def]
    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype=act_dtype)
    run = _openvino(export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {}))
    _assert_parity(net, tiny_spec, tiny_scenes[:2], run)


def test_exact_integer_reference_is_the_fake_quant_model(tiny_fcn, tiny_spec, tiny_scenes, tmp_path) -> None:
    """The numpy reference of tests/qat/int8_arith.py (ONNX's QDQ semantics in int64) against torch."""
    from .int8_arith import qdq_reference

    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype="uint8")
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {})
    _assert_parity(net, tiny_spec, tiny_scenes[:1], lambda x: qdq_reference(str(path), x))


def _int32_sums_expected(runner: str, act_dtype: str) -> bool:
    """Whether ``runner`` computes this file's 8-bit weights exactly on this CPU: int32 sums (VNNI, AMX,
    ARM dot product), or ONNX Runtime with int8 activations (measured exact on this file on an AVX2
    CPU, AMD EPYC Zen 3; the calibrated shipped model's int8-sym file is not: docs/benchmarking.md)."""
    from edgeq.runtime.cpu import int8_class, saturates_u8s8

    return not saturates_u8s8(int8_class()) or (runner == "onnxruntime" and act_dtype == "int8")


@pytest.mark.parametrize("act_dtype", ["int8", "uint8"])
@pytest.mark.parametrize("runner", ["onnxruntime", "openvino"])
def test_8bit_weights_match_where_the_cpu_sums_int8_in_int32(
    tiny_fcn,
    tiny_spec,
    tiny_scenes,
    tmp_path,  # type: ignore[no-untyped-def]
    runner,
    act_dtype,
) -> None:
    from edgeq.runtime.cpu import int8_class

    if not _int32_sums_expected(runner, act_dtype):
        pytest.skip(
            f"int8 class {int8_class()}: {runner}'s u8 x s8 pairs saturate int16 with 8-bit weights "
            + (
                "(test_8bit_weights_saturate_as_modelled_in_openvino checks that instead)"
                if runner == "openvino"
                else "(the 7-bit parity tests cover the exporter here)"
            )
        )
    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype=act_dtype)
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {})
    _assert_parity(net, tiny_spec, tiny_scenes[:2], (_ort if runner == "onnxruntime" else _openvino)(path))


_OV_ONE = """
import sys, numpy as np
sys.path.insert(0, sys.argv[4])
from sessions import openvino_compiled
np.save(sys.argv[3], openvino_compiled(sys.argv[1])(np.load(sys.argv[2]))[0])
"""


@pytest.mark.parametrize("act_dtype", ["int8", "uint8"])
def test_8bit_weights_saturate_as_modelled_in_openvino(
    tiny_fcn, tiny_spec, tiny_scenes, tmp_path, act_dtype
) -> None:  # type: ignore[no-untyped-def]
    """Where the CPU has no int32 int8 sums, OpenVINO computes the pair-saturating model of
    tests/qat/int8_arith.py, not the exact one; on newer x86 CPUs the same is asked of OpenVINO under
    ONEDNN_MAX_CPU_ISA=AVX2 (skipped when the build's int8 convolutions ignore that switch)."""
    import os
    import platform
    import subprocess
    import sys

    from edgeq.runtime.cpu import int8_class, saturates_u8s8

    from .int8_arith import qdq_reference

    pytest.importorskip("openvino")
    native = saturates_u8s8(int8_class())
    if not native and platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(f"int8 class {int8_class()}: no AVX2 to emulate on this CPU")
    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes, act_dtype=act_dtype)
    path = export_qdq_onnx(net, tiny_spec, tmp_path / "q.onnx", {})
    x = _batch(tiny_spec, tiny_scenes[1]).numpy()
    np.save(tmp_path / "x.npy", x)
    env = dict(os.environ, **({} if native else {"ONEDNN_MAX_CPU_ISA": "AVX2"}))
    subprocess.run(
        [
            sys.executable,
            "-c",
            _OV_ONE,
            str(path),
            str(tmp_path / "x.npy"),
            str(tmp_path / "y.npy"),
            str(Path(__file__).resolve().parents[1]),
        ],
        env=env,
        check=True,
        timeout=120,
    )
    got = np.load(tmp_path / "y.npy")
    bound = MAX_FLIPS * flip_bound(net)
    off_exact = float(np.abs(got - qdq_reference(str(path), x)).max())
    if not native and off_exact <= bound:
        pytest.skip(
            f"int8 class {int8_class()}: this OpenVINO's int8 convolutions ignore ONEDNN_MAX_CPU_ISA=AVX2"
        )
    assert off_exact > bound  # the exact arithmetic is not what ran: saturation happened
    assert float(np.abs(got - qdq_reference(str(path), x, pairs="saturate")).max()) <= bound


def test_short_qat_reduces_the_trainers_loss_on_a_fixed_batch(tiny_fcn, tiny_spec, tiny_scenes) -> None:
    from edgeq.qat.data import SimTransition, transition_loss

    net = _calibrated(tiny_fcn, tiny_spec, tiny_scenes)
    moves = [
        SimTransition(0, (1, 3, 30, 30), 1.0, 1.0),
        SimTransition(1, (0, 5, 20, 40), 0.5, 0.75),
        SimTransition(2, (1, 12, 44, 18), 0.0, 0.2),
        SimTransition(3, (0, 0, 32, 32), 0.5, 0.5),
    ]
    pre, post = Preprocessor(tiny_spec), Postprocessor(tiny_spec)
    with torch.no_grad():
        before = float(transition_loss(net, pre, post, tiny_scenes, moves))
    losses = finetune(
        net, tiny_fcn, tiny_spec, QATConfig(steps=12, lr=1e-3, batch=4), TuneData(tiny_scenes, moves)
    )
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
    from edgeq.qat.data import Margin, distill_loss
    from edgeq.qat.decision import DecisionVolume

    cfg = QATConfig(steps=12, lr=1e-5, margin_weight=1.0, distill_beta=0.01, calib_images=4)
    net = prepare(tiny_fcn, tiny_spec, tiny_scenes, cfg)
    vol = DecisionVolume(Postprocessor(tiny_spec))
    xs = [_batch(tiny_spec, s) for s in tiny_scenes]

    def total() -> float:
        with torch.no_grad():
            return sum(float(distill_loss(net, tiny_fcn, x, 0.01, Margin(vol, 1.0))) for x in xs)

    before = total()
    losses = finetune(net, tiny_fcn, tiny_spec, cfg, TuneData(tiny_scenes))
    assert len(losses) == 12 and np.isfinite(total()) and np.isfinite(before)
    # the objective it optimises falls over the steps (a single before/after total on 4 scenes is
    # too noisy a measure at this learning rate: the activation ranges move with the weights)
    assert np.mean(losses[-4:]) < np.mean(losses[:4])
