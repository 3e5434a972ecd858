"""Model zoo registry: one table of architectures, one factory.

Every model takes (N, 4, R, R) normalised RGB-D and returns (N, 2, 20, 20) Q values,
channel 0 push, channel 1 grasp. ``R`` is the model's ``input_size``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional

from torch import nn

from ..errors import choice_error
from ..runtime.spec import ModelSpec


@dataclass(frozen=True)
class ModelInfo:
    name: str
    family: str  # "fcn" | "vpg"
    input_size: int
    builder: Callable[..., nn.Module]
    paper_macs: str  # the paper's Table 1 (or text) figure, per image ("-": not in the paper)
    exact_macs: int  # the exact per-image count by docs/design.md §3's convention
    exact_params: int
    description: str = ""


_REGISTRY: Dict[str, ModelInfo] = {}


def register(info: ModelInfo) -> ModelInfo:
    _REGISTRY[info.name] = info
    return info


def list_models() -> List[str]:
    """Names of all zoo models, in Table 1 order, then the VPG baseline, then the narrow drafts."""
    return list(_REGISTRY)


def model_info(name: str) -> ModelInfo:
    key = name.lower() if isinstance(name, str) else name
    if key not in _REGISTRY:
        raise choice_error("model", name, _REGISTRY)
    return _REGISTRY[key]


def create_model(name: str, **kw: Any) -> nn.Module:
    """Build zoo model ``name`` (see :func:`list_models`) with fresh initial weights."""
    info = model_info(name)
    return info.builder(**kw)


def default_spec(name: str, **overrides: Any) -> ModelSpec:
    """The model spec of zoo model ``name`` with docs/design.md §2 defaults."""
    info = model_info(name)
    return ModelSpec(arch=info.name, input_size=info.input_size, **overrides)


def find(predicate: Callable[[ModelInfo], bool]) -> Optional[ModelInfo]:
    for info in _REGISTRY.values():
        if predicate(info):
            return info
    return None
