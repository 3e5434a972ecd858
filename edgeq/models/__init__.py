"""The edgeq model zoo: the paper's FCN family (Table 1), the VPG DenseNet baseline and narrow
FCN drafts (every layer's channels divided, same geometry) that ``edgeq distill`` trains."""

from __future__ import annotations

from functools import partial
from typing import Tuple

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


def _register_fcn(row: Tuple[str, int, int, int, str, int, int]) -> None:
    """One FCN of the zoo from its row (name, input size, layers, width divisor, paper MACs, exact
    MACs per image, params): the paper's (divisor 1) or a draft at 1/divisor of its channels."""
    name, size, layers, divisor, paper, macs, params = row
    what = f"FCN {size}x{size}, {layers} ConvBN layers"
    register(
        ModelInfo(
            name=name,
            family="fcn",
            input_size=size,
            builder=partial(FCN, input_size=size, num_layers=layers, width_divisor=divisor),
            paper_macs=paper,
            exact_macs=macs,
            exact_params=params,
            description=f"{what} (Ferraro et al. 2022)"
            if divisor == 1
            else f"{what} at 1/{divisor} of the channels: a draft (edgeq distill) for fcn-{size}-{layers}l",
        )
    )


for _name, _size, _layers, _paper, _macs, _params in _FCN_TABLE:
    _register_fcn((_name, _size, _layers, 1, _paper, _macs, _params))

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
    _register_fcn((_name, _size, _layers, _div, "-", _macs, _params))

__all__ = [
    "FCN",
    "VPGNet",
    "ModelInfo",
    "create_model",
    "default_spec",
    "list_models",
    "model_info",
]
