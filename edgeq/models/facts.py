"""Facts about a model for `edgeq info`: params, MACs per image and per decision step."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

from ..errors import EdgeqError
from ..runtime.spec import ModelSpec
from . import create_model, list_models, model_info
from .counting import count


@dataclass(frozen=True)
class ModelFacts:
    name: str
    input_size: int
    num_rotations: int
    params: int
    params_used: int
    macs_per_image: int
    paper_macs: str
    source: str  # "zoo" or the checkpoint path

    @property
    def macs_per_step(self) -> int:
        return self.macs_per_image * self.num_rotations


def human(n: float, unit: str = "") -> str:
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(n) >= div:
            return f"{n / div:.2f}{suffix}{unit}"
    return f"{n:.0f}{unit}"


def facts(name_or_path: str) -> ModelFacts:
    """Count a zoo model by name, or the model in a checkpoint file."""
    path = Path(name_or_path)
    if name_or_path.lower() in list_models():
        import torch

        info = model_info(name_or_path)
        with torch.device("meta"):  # counting needs shapes only: no weights are initialised
            model = create_model(info.name)
        spec = ModelSpec(arch=info.name, input_size=info.input_size)
        source = "zoo"
    elif path.suffix in (".pt", ".pth") or path.is_file():
        from .checkpoint import load

        ckpt = load(path)
        model, spec, info = ckpt.build_model(), ckpt.spec, model_info(ckpt.arch)
        source = str(path)
    else:
        model_info(name_or_path)  # raises the did-you-mean error
        raise EdgeqError(f"'{name_or_path}' is neither a zoo model nor a file")
    c = count(model, spec.input_size)
    return ModelFacts(
        info.name,
        spec.input_size,
        spec.num_rotations,
        c.params,
        c.params_used,
        c.macs,
        info.paper_macs,
        source,
    )


def table1() -> List[ModelFacts]:
    return [facts(n) for n in list_models()]


def format_facts(f: ModelFacts) -> str:
    lines = [
        f"model            {f.name} ({f.source})",
        f"input            4 x {f.input_size} x {f.input_size} (normalised RGB-D), {f.num_rotations} "
        "rotations per step",
        "output           2 x 20 x 20 per rotation (push, grasp)",
        f"params           {f.params:,} ({human(f.params)})",
    ]
    if f.params_used != f.params:
        lines.append(
            f"params (used)    {f.params_used:,} ({human(f.params_used)}) without modules that never run "
            "(VPG: the four ImageNet classifiers)"
        )
    lines += [
        f"MACs / image     {f.macs_per_image:,} ({human(f.macs_per_image)}; paper: {f.paper_macs})",
        f"MACs / step      {f.macs_per_step:,} ({human(f.macs_per_step)}, x{f.num_rotations} rotations)",
    ]
    return "\n".join(lines)


def format_table1(rows: Optional[List[ModelFacts]] = None) -> str:
    rows = rows or table1()
    w = max(len("model"), *(len(f.name) for f in rows))  # the name column: the longest name
    head = (
        f"{'model':<{w}} {'input':>5} {'paper MACs':>10} {'exact MACs / image':>20} {'GMAC / step':>11} "
        f"{'params':>12} {'params used':>12}"
    )
    out = [head, "-" * len(head)]
    for f in rows:
        out.append(
            f"{f.name:<{w}} {f.input_size:>5} {f.paper_macs:>10} {f.macs_per_image:>20,} "
            f"{f.macs_per_step / 1e9:>11.2f} {f.params:>12,} {f.params_used:>12,}"
        )
    out.append(
        "MACs counted as torchinfo does (conv weights x output pixels + bias; BatchNorm 2C per image)."
    )
    out.append(
        "'params' counts every parameter (VPG: incl. four unused ImageNet classifiers); 'params used' only "
        "modules that run."
    )
    return "\n".join(out)
