"""Quantization-aware fine-tuning: FP32 checkpoint -> fake-quant fine-tune -> QDQ ONNX.

Steps (DESIGN.md section 6; paper: 200 steps): load the trained FP32 model, fold BatchNorm,
insert fake quantization (:class:`~edgeq.qat.model.QATNet`), calibrate the activation ranges on
real inputs, then fine-tune with the straight-through estimator on either simulator
transitions (the trainer's executed-pixel Huber loss) or heightmaps (distillation to the FP32 Q
maps); see :mod:`edgeq.qat.data`. Adam is used for the short fine-tune (its step does not depend
on the loss scale, so both objectives share one learning rate). The result is written as a QDQ
ONNX plus a loss-curve PNG and a JSON summary beside it.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from ..errors import EdgeqError
from ..fileio import atomic_path, atomic_write_text
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from .data import Heightmap, SimTransition, collect_sim_transitions, distill_loss, transition_loss
from .fakequant import ACT_DTYPES, OBSERVERS
from .model import QATNet


@dataclass(frozen=True)
class QATConfig:
    """Options of one QAT run."""

    steps: int = 200
    """Fine-tuning steps (paper: 200)."""
    lr: float = 1e-5
    """Adam learning rate: small, the model is already trained."""
    batch: int = 4
    """Transitions per step (--sim); distillation uses one heightmap's 16 rotations per step."""
    calib_images: int = 32
    """Heightmaps whose 16-rotation batches calibrate the activation ranges before fine-tuning."""
    act_dtype: str = "int8"
    """Activation quantization: int8 symmetric (TensorRT-compatible) or uint8 affine."""
    observer: str = "freeze"
    """Activation ranges after calibration: frozen, or tracked by an EMA while fine-tuning."""
    quantize_head: bool = False
    """Quantize the 1x1 head too (edgeq calibrate keeps it in float)."""
    sim_transitions: int = 32
    """Greedy FP32 actions played in the simulator to collect transitions (--sim)."""
    gamma: float = 0.5
    """Discount of the sim transitions' targets (VPG: 0.5)."""
    seed: int = 0
    """Seeds the batch draws and the simulator."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "calib_images", "sim_transitions"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise EdgeqError(f"QAT {name} {v!r} is not accepted; expected a positive int")
        if not self.lr > 0:
            raise EdgeqError(f"QAT lr {self.lr!r} is not accepted; expected > 0")
        if self.act_dtype not in ACT_DTYPES:
            raise EdgeqError(f"activation dtype '{self.act_dtype}' is not accepted; valid: {', '.join(ACT_DTYPES)}")
        if self.observer not in OBSERVERS:
            raise EdgeqError(f"observer '{self.observer}' is not accepted; valid: {', '.join(OBSERVERS)}")


@dataclass
class QATResult:
    """What a run did: objective, losses per step, and (after export) where it wrote."""

    objective: str  # "sim-transitions" | "distillation"
    data: str
    losses: List[float] = field(default_factory=list)
    calib_batches: int = 0
    onnx_path: Optional[str] = None
    png_path: Optional[str] = None

    @property
    def loss_start(self) -> float:
        return self.losses[0] if self.losses else float("nan")

    @property
    def loss_end(self) -> float:
        tail = self.losses[-max(1, len(self.losses) // 10):]
        return float(np.mean(tail)) if tail else float("nan")


def prepare(model: nn.Module, spec: ModelSpec, calib: Sequence[Heightmap], config: QATConfig) -> QATNet:
    """Fold, insert fake quantization, calibrate on ``calib`` heightmaps (first N)."""
    if not calib:
        raise EdgeqError("QAT needs heightmaps to calibrate on; give --data DIR or --sim")
    net = QATNet.from_model(copy.deepcopy(model), config.act_dtype, config.observer, config.quantize_head)
    pre = Preprocessor(spec)
    n = min(config.calib_images, len(calib))
    net.calibrate(torch.from_numpy(pre(*calib[i])) for i in range(n))
    return net


def finetune(
    net: QATNet,
    teacher: nn.Module,
    spec: ModelSpec,
    config: QATConfig,
    heightmaps: Sequence[Heightmap],
    transitions: Optional[Sequence[SimTransition]] = None,
    progress: Optional[Any] = None,
) -> List[float]:
    """``config.steps`` Adam steps on the fake-quant net; returns the loss of every step.

    With ``transitions`` (states in ``heightmaps``): executed-pixel Huber loss on ``config.batch``
    random transitions per step; without: distillation to ``teacher`` on the 16 rotations of one
    random heightmap per step.
    """
    pre, post = Preprocessor(spec), Postprocessor(spec)
    rng = np.random.default_rng(config.seed)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=config.lr)
    teacher = teacher.eval()
    net.train()
    losses: List[float] = []
    for _ in range(config.steps):
        if transitions:
            idx = rng.choice(len(transitions), size=min(config.batch, len(transitions)), replace=False)
            loss = transition_loss(net, pre, post, heightmaps, [transitions[i] for i in idx])
        else:
            i = int(rng.integers(len(heightmaps)))
            loss = distill_loss(net, teacher, torch.from_numpy(pre(*heightmaps[i])))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress()
    net.eval()
    return losses


def run_qat(
    checkpoint: Union[str, Path],
    out_path: Union[str, Path],
    config: QATConfig = QATConfig(),
    data_dir: Optional[Union[str, Path]] = None,
    sim: bool = False,
    show_progress: bool = True,
) -> QATResult:
    """``edgeq qat``: checkpoint -> QDQ ONNX at ``out_path`` (+ ``.qat.png``, ``.qat.json``)."""
    from .. import __version__
    from ..models.checkpoint import load
    from .export import export_qdq_onnx

    if (data_dir is None) == (not sim):
        raise EdgeqError("give exactly one data source: --data DIR (distillation) or --sim (simulator transitions)")
    ckpt = load(checkpoint)
    model, spec = ckpt.build_model(), ckpt.spec
    torch.manual_seed(config.seed)
    with _Progress(show_progress) as bar:
        transitions: Optional[List[SimTransition]] = None
        if sim:
            task = bar.add("playing the FP32 policy in the simulator", config.sim_transitions)
            states, transitions = collect_sim_transitions(
                model, Preprocessor(spec), Postprocessor(spec), config.sim_transitions, config.seed, config.gamma,
                on_step=lambda n: bar.update(task, n))
            heightmaps: Sequence[Heightmap] = states
            result = QATResult("sim-transitions", f"simulator, {len(transitions)} transitions (seed {config.seed})")
        else:
            from ..data import open_source

            source = open_source(data_dir)
            heightmaps = source
            result = QATResult("distillation", f"{source.description}: {len(source)} heightmaps")
        net = prepare(model, spec, heightmaps, config)
        result.calib_batches = min(config.calib_images, len(heightmaps))
        task = bar.add(f"QAT fine-tune ({result.objective})", config.steps)
        step = [0]

        def tick() -> None:
            step[0] += 1
            bar.update(task, step[0])

        result.losses = finetune(net, model, spec, config, heightmaps, transitions, tick)
    info: Dict[str, Any] = {
        "edgeq_version": __version__,
        "source_sha256": ckpt.sha256,
        "qat": dict(asdict(config), objective=result.objective, data=result.data,
                    loss_start=result.loss_start, loss_end=result.loss_end),
    }
    out_path = Path(out_path)
    export_qdq_onnx(net, spec, out_path, info)
    result.onnx_path = str(out_path)
    result.png_path = str(write_loss_png(result, out_path.with_suffix(".qat.png")))
    summary = dict(asdict(result), loss_start=result.loss_start, loss_end=result.loss_end, config=asdict(config))
    atomic_write_text(out_path.with_suffix(".qat.json"), json.dumps(summary, indent=2) + "\n")
    return result


def write_loss_png(result: QATResult, path: Path) -> Path:
    """Loss per step (and its running mean) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=120)
    y = np.asarray(result.losses)
    ax.plot(np.arange(1, len(y) + 1), y, lw=0.8, alpha=0.5, label="step loss")
    if len(y) >= 5:
        k = max(2, len(y) // 20)
        ax.plot(np.arange(k, len(y) + 1), np.convolve(y, np.ones(k) / k, mode="valid"), lw=1.6, label=f"mean of {k}")
    ax.set_xlabel("QAT step")
    ax.set_ylabel("Huber loss")
    ax.set_title(f"QAT fine-tune ({result.objective})", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


class _Progress:
    """rich progress bars, or nothing (tests, non-interactive use)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None

    def __enter__(self) -> _Progress:
        if self.enabled:
            from rich.progress import Progress

            self.bar = Progress(transient=False)
            self.bar.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def add(self, what: str, total: int) -> int:
        return self.bar.add_task(what, total=total) if self.bar is not None else 0

    def update(self, task: int, done: int) -> None:
        if self.bar is not None:
            self.bar.update(task, completed=done)
