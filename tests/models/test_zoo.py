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

# Narrow drafts of FCN 160-4L, counted by hand with docs/design.md §3's rule: channels c = (32, 64,
# 128, 256) / d; convs 5x5 at 80 and 40 px, 3x3 at 20 px; BatchNorm 2c per image, head (2c5 + 2) x 400.
# d = 4: 4*8*25*6400 + 8*8*25*6400 + 8*16*25*1600 + 16*16*25*1600 + 16*32*9*400 + 32*32*9*400
#        + 32*64*9*400 + 64*64*9*400 + 130*400 + 2*2*(8+16+32+64) = 58,420,480.
DRAFTS = {
    "fcn-160-4l-w2": (160, 2, 223_336_160, 324_098),
    "fcn-160-4l-w4": (160, 4, 58_420_480, 81_730),
    "fcn-160-4l-w8": (160, 8, 15_898_640, 20_786),
}


def _draft_counts(d: int) -> tuple:
    """(MACs per image, params) of FCN 160-4L at 1/d width, from the layer rule by arithmetic."""
    c = [32 // d, 64 // d, 128 // d, 256 // d]
    convs = [  # (cin, cout, k, output side)
        (4, c[0], 5, 80), (c[0], c[0], 5, 80), (c[0], c[1], 5, 40), (c[1], c[1], 5, 40),
        (c[1], c[2], 3, 20), (c[2], c[2], 3, 20), (c[2], c[3], 3, 20), (c[3], c[3], 3, 20),
    ]  # fmt: skip
    weights = [cin * cout * k * k for cin, cout, k, _ in convs]
    bn = [2 * cout for _, cout, _, _ in convs]
    head = 2 * c[3] + 2
    macs = sum(w * side * side for w, (_, _, _, side) in zip(weights, convs)) + sum(bn) + head * 400
    params = sum(weights) + sum(bn) + head
    return macs, params


def test_zoo_lists_the_paper_models_vpg_and_the_drafts() -> None:
    assert list_models() == list(TABLE1) + ["vpg"] + list(DRAFTS)


@pytest.mark.parametrize("name", list(DRAFTS))
def test_draft_exact_macs_and_params(name: str) -> None:
    size, d, macs, params = DRAFTS[name]
    assert _draft_counts(d) == (macs, params)
    model = create_model(name)
    c = count(model, size)
    assert (c.macs, c.params) == (macs, params)
    info = model_info(name)
    assert (info.input_size, info.exact_macs, info.exact_params) == (size, macs, params)
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    full = [m for m in create_model("fcn-160-4l").modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(m.kernel_size, m.stride, m.padding) for m in convs] == [
        (m.kernel_size, m.stride, m.padding) for m in full
    ]
    assert [m.out_channels for m in convs] == [m.out_channels // d for m in full[:-1]] + [2]
    with torch.no_grad():
        assert model.eval()(torch.randn(3, 4, size, size)).shape == (3, 2, 20, 20)


def test_width_divisor_is_checked() -> None:
    from edgeq.models.fcn import FCN

    with pytest.raises(EdgeqError) as e:
        FCN(160, 4, width_divisor=3)
    assert "width_divisor 3" in str(e.value) and "1, 2, 4, 8, 16" in str(e.value)


@pytest.mark.parametrize("name", list(TABLE1))
def test_fcn_exact_macs_and_params(name: str) -> None:
    size, macs, params = TABLE1[name]
    model = create_model(name)
    c = count(model, size)
    assert c.macs == macs
    assert c.params == params
    info = model_info(name)
    assert (info.input_size, info.exact_macs, info.exact_params) == (size, macs, params)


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
