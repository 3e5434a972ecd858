"""The edgeq model zoo: the paper's FCN family (Table 1), the VPG DenseNet baseline and narrow
FCN drafts (every layer's channels divided, same geometry) that ``edgeq distill`` trains."""

from __future__ import annotations

from functools import partial

from .fcn import FCN
from .registry import ModelInfo, create_model, default_spec, list_models, model_info, register
from .vpg import VPGNet

# name, input size, layers, Table 1 MACs, exact MACs per image, params
_FCN_TABLE = [
    ("fcn-640-5l", 640, 5, "3.49G", 3_493_276_384, 1_308_418),
    ("fcn-320-5l", 320, 5, "1.14G", 1_138_895_584, 1_308_418),
    ("fcn-320-4l", 320, 4, "2.43G", 2_428_316_320, 1_290_754),
    ("fcn-160-5l", 160, 5, "616.66M", 616_655_584, 1_308_418),
    ("fcn-160-4l", 160, 4, "872.66M", 872_655_520, 1_290_754),
    ("fcn-160-3l", 160, 3, "1.4G", 1_404_316_192, 1_217_026),
    ("fcn-80-5l", 80, 5, "532.18M", 532_175_584, 1_308_418),
    ("fcn-80-4l", 80, 4, "550.1M", 550_095_520, 1_290_754),
    ("fcn-80-3l", 80, 3, "616.66M", 616_655_392, 1_217_026),
]

for _name, _size, _layers, _paper, _macs, _params in _FCN_TABLE:
    register(
        ModelInfo(
            name=_name,
            family="fcn",
            input_size=_size,
            builder=partial(FCN, input_size=_size, num_layers=_layers),
            paper_macs=_paper,
            exact_macs=_macs,
            exact_params=_params,
            description=f"FCN {_size}x{_size}, {_layers} ConvBN layers (Ferraro et al. 2022)",
        )
    )

# name, input size, layers, width divisor, exact MACs per image, params (not in the paper)
_DRAFT_TABLE = [
    ("fcn-160-4l-w2", 160, 4, 2, 223_336_160, 324_098),
    ("fcn-160-4l-w4", 160, 4, 4, 58_420_480, 81_730),
    ("fcn-160-4l-w8", 160, 4, 8, 15_898_640, 20_786),
]

register(
    ModelInfo(
        name="vpg",
        family="vpg",
        input_size=640,
        builder=VPGNet,
        paper_macs="92.6G",
        exact_macs=92_615_869_440,  # 4 trunks at 640 + 2 heads; classifiers never run
        exact_params=32_186_144,
        description="VPG reinforcement_net: 4 DenseNet-121 trunks + 2 heads (Zeng et al. 2018)",
    )
)

for _name, _size, _layers, _div, _macs, _params in _DRAFT_TABLE:
    register(
        ModelInfo(
            name=_name,
            family="fcn",
            input_size=_size,
            builder=partial(FCN, input_size=_size, num_layers=_layers, width_divisor=_div),
            paper_macs="-",
            exact_macs=_macs,
            exact_params=_params,
            description=(
                f"FCN {_size}x{_size}, {_layers} ConvBN layers at 1/{_div} of the channels: a draft "
                f"(edgeq distill) for fcn-{_size}-{_layers}l"
            ),
        )
    )

__all__ = [
    "FCN",
    "VPGNet",
    "ModelInfo",
    "create_model",
    "default_spec",
    "list_models",
    "model_info",
]
