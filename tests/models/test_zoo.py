"""The model zoo reproduces the paper's Table 1 and VPG's figures exactly (docs/design.md §3)."""

from __future__ import annotations

import pytest
import torch

from edgeq.errors import EdgeqError
from edgeq.models import create_model, list_models, model_info
from edgeq.models.counting import count

# Independent reference: docs/design.md §3 table (exact MACs per image, params).
TABLE1 = {
    "fcn-640-5l": (640, 3_493_276_384, 1_308_418),
    "fcn-320-5l": (320, 1_138_895_584, 1_308_418),
    "fcn-320-4l": (320, 2_428_316_320, 1_290_754),
    "fcn-160-5l": (160, 616_655_584, 1_308_418),
    "fcn-160-4l": (160, 872_655_520, 1_290_754),
    "fcn-160-3l": (160, 1_404_316_192, 1_217_026),
    "fcn-80-5l": (80, 532_175_584, 1_308_418),
    "fcn-80-4l": (80, 550_095_520, 1_290_754),
    "fcn-80-3l": (80, 616_655_392, 1_217_026),
}


def test_zoo_lists_the_paper_models_and_vpg() -> None:
    assert list_models() == list(TABLE1) + ["vpg"]


@pytest.mark.parametrize("name", list(TABLE1))
def test_fcn_exact_macs_and_params(name: str) -> None:
    size, macs, params = TABLE1[name]
    model = create_model(name)
    c = count(model, size)
    assert c.macs == macs
    assert c.params == params
    assert model_info(name).input_size == size


def test_fcn_160_4l_step_is_13_96_gmac() -> None:
    c = count(create_model("fcn-160-4l"), 160)
    assert round(c.macs * 16 / 1e9, 2) == 13.96


def test_fcn_layer_rule() -> None:
    """4L drops ConvBN1, 3L drops ConvBN1-2; kernels 5,5,5,3,3; strides until 20x20."""
    m = create_model("fcn-160-4l")
    assert list(m.features._modules) == ["convbn2", "convbn3", "convbn4", "convbn5"]
    convs = [mod for mod in m.features.modules() if isinstance(mod, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [5, 5, 5, 5, 3, 3, 3, 3]
    assert [c.stride[0] for c in convs] == [2, 1, 2, 1, 2, 1, 1, 1]
    assert all(c.bias is None for c in convs)
    assert m.head.bias is not None and m.head.out_channels == 2
    m3 = create_model("fcn-80-3l")
    assert list(m3.features._modules) == ["convbn3", "convbn4", "convbn5"]


def test_vpg_figures() -> None:
    """92.6 GMAC per 640x640 image; 32.19M params with the 4 ImageNet classifiers, 28.09M without."""
    model = create_model("vpg")
    c = count(model, 640)
    assert round(c.macs / 1e9, 1) == 92.6
    assert c.params == 32_186_144 and round(c.params / 1e6, 2) == 32.19
    assert c.params_used == 28_086_144 and round(c.params_used / 1e6, 2) == 28.09
    heads = [
        m
        for n, m in model.named_modules()
        if ("push-" in n or "grasp-" in n) and isinstance(m, torch.nn.Conv2d)
    ]
    assert len(heads) == 4 and all(h.bias is None for h in heads)


@pytest.mark.parametrize("name", list(TABLE1))
def test_fcn_forward_contract(name: str) -> None:
    size = TABLE1[name][0]
    torch.manual_seed(0)
    model = create_model(name).eval()
    with torch.no_grad():
        out = model(torch.randn(16, 4, size, size))
    assert out.shape == (16, 2, 20, 20)
    assert torch.isfinite(out).all()


def test_vpg_forward_contract() -> None:
    # Shape of the full 16-rotation batch, propagated without compute (meta tensors) ...
    with torch.device("meta"):
        meta = create_model("vpg").eval()
        assert meta(torch.empty(16, 4, 640, 640)).shape == (16, 2, 20, 20)
    # ... and one real image through the real network.
    torch.manual_seed(0)
    model = create_model("vpg").eval()
    with torch.no_grad():
        out = model(torch.randn(1, 4, 640, 640))
    assert out.shape == (1, 2, 20, 20) and torch.isfinite(out).all()


def test_vpg_module_names_match_vpg_code() -> None:
    keys = create_model("vpg").state_dict().keys()
    for k in (
        "push_color_trunk.features.conv0.weight",
        "push_depth_trunk.features.denseblock1.denselayer1.norm1.running_mean",
        "grasp_color_trunk.features.transition3.conv.weight",
        "grasp_depth_trunk.features.norm5.bias",
        "push_color_trunk.classifier.weight",
        "pushnet.push-norm0.weight",
        "pushnet.push-conv1.weight",
        "graspnet.grasp-conv0.weight",
    ):
        assert k in keys, k


def test_unknown_model_name_did_you_mean() -> None:
    with pytest.raises(EdgeqError) as e:
        create_model("fcn-160-4k")
    msg = str(e.value)
    assert "fcn-160-4k" in msg and "did you mean 'fcn-160-4l'" in msg and "vpg" in msg
    assert "\n" not in msg
