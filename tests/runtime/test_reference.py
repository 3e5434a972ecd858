"""The numpy runtime reproduces VPG's torch decision step (conventions pinned, docs/design.md §2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest_runtime import (
    TinyQNet,
    vpg_reference_batch,
    vpg_reference_q,
    vpg_reference_q_from_output,
)
from decisions import assert_same_decision, assert_same_or_tied

from edgeq import Runtime
from edgeq.models import default_spec
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.preprocess import Preprocessor


@pytest.mark.parametrize("arch", ["fcn-640-5l", "fcn-320-5l", "fcn-160-4l", "fcn-80-5l"])
def test_preprocess_matches_torch(arch: str, scenes) -> None:  # type: ignore[no-untyped-def]
    spec = default_spec(arch)
    pre = Preprocessor(spec)
    for color, depth in scenes[: 1 if spec.input_size > 320 else 2]:
        ours = pre(color, depth)
        ref = vpg_reference_batch(spec, color, depth).numpy()
        assert ours.shape == ref.shape == (16, 4, spec.input_size, spec.input_size)
        np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=0)


def test_postprocess_matches_torch(spec, scenes) -> None:  # type: ignore[no-untyped-def]
    post = Postprocessor(spec)
    rng = np.random.default_rng(3)
    for _ in range(3):
        net_out = rng.normal(size=(16, 2, 20, 20)).astype(np.float32)
        ref = vpg_reference_q_from_output(spec, torch.from_numpy(net_out))
        ours = post.full_q(post.unrotate(net_out))
        np.testing.assert_allclose(ours, ref, atol=1e-5, rtol=0)
        key, q = post.best(post.unrotate(net_out))
        assert_same_decision(key, ref, 1e-5)
        assert q == pytest.approx(float(ref.max()), abs=1e-5)


#: Q error of a step against VPG's torch step on the same net: torch on the same machine rounds
#: alike up to operation order (1e-6 covers it); another library's fp32 kernels differ by up to 1e-4.
TORCH_Q_ERROR, ORT_Q_ERROR = 1e-6, 1e-4


def test_torch_and_ort_fp32_match_vpg_step(tiny: TinyQNet, onnx_path, spec, scenes) -> None:  # type: ignore[no-untyped-def]
    """>= 50 tabletop scenes: the same action as VPG's torch step, for torch and ort-fp32."""
    assert len(scenes) >= 50
    rt_torch = Runtime.from_module(tiny, spec)
    rt_ort = Runtime(onnx_path, backend="ort-fp32")
    decided = 0
    for color, depth in scenes:
        ref = vpg_reference_q(tiny, spec, color, depth)
        assert_same_or_tied(rt_torch.step(color, depth, previous=None).key(), ref, TORCH_Q_ERROR)
        decided += assert_same_or_tied(rt_ort.step(color, depth, previous=None).key(), ref, ORT_Q_ERROR)
    assert decided >= len(scenes) // 2  # the scenes are mostly not near-ties: equality was tested


def test_checkpoint_through_torch_backend(tmp_path, scenes) -> None:  # type: ignore[no-untyped-def]
    """A real zoo checkpoint (.pt) on the torch backend: same action as the torch reference."""
    from edgeq.models.checkpoint import init_checkpoint, load

    path = init_checkpoint(tmp_path / "fcn.pt", "fcn-80-5l", seed=0)
    ckpt = load(path)
    model = ckpt.build_model()
    rt = Runtime(path)  # auto -> torch for .pt
    assert rt.backend.name == "torch"
    for color, depth in scenes[:2]:
        ref = vpg_reference_q(model, ckpt.spec, color, depth)
        assert_same_or_tied(rt.step(color, depth, previous=None).key(), ref, TORCH_Q_ERROR)
