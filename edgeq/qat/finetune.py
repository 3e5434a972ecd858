"""Quantization-aware fine-tuning: FP32 checkpoint -> fake-quant fine-tune -> QDQ ONNX.

Steps (docs/design.md §6; paper: 200 steps): load the trained FP32 model, fold BatchNorm,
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
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from ..errors import EdgeqError
from ..fileio import atomic_path, atomic_write_text, save_figure
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from ..runtime.spec import ModelSpec
from .data import (
    Heightmap,
    Margin,
    SimPlay,
    SimTransition,
    collect_sim_transitions,
    distill_loss,
    transition_loss,
)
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
    states: int = 1000
    """Policy states rolled out for distillation when the data is ``sim``."""
    calib_images: int = 32
    """Heightmaps whose 16-rotation batches calibrate the activation ranges before fine-tuning."""
    act_dtype: str = "int8"
    """Activation quantization: int8 symmetric (TensorRT-compatible) or uint8 affine."""
    observer: str = "percentile"
    """Activation range observer: percentile | histogram | minmax (edgeq.qat.fakequant)."""
    ema: bool = False
    """Track the ranges by an EMA while fine-tuning (else frozen after calibration)."""
    margin_weight: float = 1.0
    """Distillation: weight of the margin term keeping the FP32 argmax on top (0: Huber only)."""
    margin_keep: float = 0.5
    """Distillation: share of the FP32 gap the student must keep below the FP32 argmax."""
    distill_beta: float = 0.01
    """Distillation: Huber threshold (Q units; below it the loss is quadratic)."""
    quantize_head: bool = False
    """Quantize the 1x1 head too (edgeq calibrate keeps it in float)."""
    sim_transitions: int = 32
    """Greedy FP32 actions played in the simulator to collect transitions (--sim)."""
    gamma: float = 0.5
    """Discount of the sim transitions' targets (VPG: 0.5)."""
    seed: int = 0
    """Seeds the batch draws and the simulator."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "calib_images", "sim_transitions", "states"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise EdgeqError(f"QAT {name} {v!r} is not accepted; expected a positive int")
        if not self.lr > 0:
            raise EdgeqError(f"QAT lr {self.lr!r} is not accepted; expected > 0")
        if self.act_dtype not in ACT_DTYPES:
            raise EdgeqError(
                f"activation dtype '{self.act_dtype}' is not accepted; valid: {', '.join(ACT_DTYPES)}"
            )
        if self.margin_weight < 0 or not 0 <= self.margin_keep <= 1 or not self.distill_beta > 0:
            raise EdgeqError(
                f"QAT margin weight {self.margin_weight} (>= 0), keep {self.margin_keep} (0..1), "
                f"beta {self.distill_beta} (> 0): one is not accepted"
            )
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
        tail = self.losses[-max(1, len(self.losses) // 10) :]
        return float(np.mean(tail)) if tail else float("nan")


def prepare(model: nn.Module, spec: ModelSpec, calib: Sequence[Heightmap], config: QATConfig) -> QATNet:
    """Fold, insert fake quantization, calibrate on ``calib`` heightmaps (first N)."""
    if not calib:
        raise EdgeqError(
            "QAT needs heightmaps to calibrate on; give data_dir or sim=True", params=("data_dir", "sim")
        )
    net = QATNet.from_model(
        copy.deepcopy(model), config.act_dtype, config.observer, config.quantize_head, config.ema
    )
    pre = Preprocessor(spec)
    n = min(config.calib_images, len(calib))
    net.calibrate(torch.from_numpy(pre(*calib[i])) for i in range(n))
    return net


@dataclass(frozen=True)
class TuneData:
    """What the fine-tune learns from: the ``heightmaps`` and, from the simulator, the
    ``transitions`` over them (None: distillation on the heightmaps)."""

    heightmaps: Sequence[Heightmap]
    transitions: Optional[Sequence[SimTransition]] = None


def finetune(
    net: QATNet,
    teacher: nn.Module,
    spec: ModelSpec,
    config: QATConfig,
    data: TuneData,
    progress: Optional[Any] = None,
) -> List[float]:
    """``config.steps`` Adam steps on the fake-quant net; returns the loss of every step.

    With ``data.transitions`` (states in ``data.heightmaps``): executed-pixel Huber loss on ``config.batch``
    random transitions per step; without: distillation to ``teacher`` on the 16 rotations of one
    random heightmap per step (Huber + margin term, :func:`~edgeq.qat.data.distill_loss`).
    """
    from .decision import DecisionVolume

    heightmaps, transitions = data.heightmaps, data.transitions
    pre, post = Preprocessor(spec), Postprocessor(spec)
    margin = Margin(DecisionVolume(post), config.margin_weight, config.margin_keep)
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
            loss = distill_loss(
                net, teacher, torch.from_numpy(pre(*heightmaps[i])), config.distill_beta, margin
            )
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress()
    net.eval()
    return losses


def distill_states(data: Any, checkpoint: Path, out_path: Path, config: QATConfig, progress: bool) -> Any:
    """Heightmaps to distil on: ``sim`` (policy states of the checkpoint, cached beside the output),
    a policy-state ``.npz`` cache, or a heightmap folder."""
    from ..data import open_source
    from ..data.policy_states import RolloutOptions, load_cache, policy_states

    if str(data) == "sim":
        return policy_states(
            checkpoint,
            config.states,
            config.seed,
            RolloutOptions(backend="torch"),
            out_path.parent / "policy-states",
            progress,
        )
    path = Path(data)
    if path.suffix == ".npz" and path.is_file():
        states = load_cache(path)
        if states is None:
            raise EdgeqError(f"'{path}' is not a policy-state file")
        return states
    return open_source(path)


def run_qat(
    checkpoint: Union[str, Path],
    out_path: Union[str, Path],
    config: QATConfig = QATConfig(),
    data_dir: Optional[Union[str, Path]] = None,
    sim: bool = False,
    show_progress: bool = True,
) -> QATResult:
    """``edgeq qat``: checkpoint -> QDQ ONNX at ``out_path`` (+ ``.qat.png``, ``.qat.json``)."""
    from ..models.checkpoint import load
    from ..progress import Bar
    from ..version import __version__
    from .export import export_qdq_onnx

    if (data_dir is None) == (not sim):
        raise EdgeqError(
            "give exactly one data source: data_dir (distillation on heightmaps) or sim=True "
            "(simulator transitions)",
            params=("data_dir", "sim"),
        )
    ckpt = load(checkpoint)
    model, spec = ckpt.build_model(), ckpt.spec
    out_path = Path(out_path)
    torch.manual_seed(config.seed)
    transitions: Optional[List[SimTransition]] = None
    if sim:
        with Bar("playing the FP32 policy in the simulator", config.sim_transitions, show_progress) as bar:
            heightmaps, transitions = collect_sim_transitions(
                model,
                Preprocessor(spec),
                Postprocessor(spec),
                SimPlay(config.sim_transitions, config.seed, config.gamma),
                on_step=lambda n: bar.advance(1),
            )
        result = QATResult(
            "sim-transitions", f"simulator, {len(transitions)} transitions (seed {config.seed})"
        )
    else:
        heightmaps = distill_states(data_dir, Path(checkpoint), out_path, config, show_progress)
        result = QATResult("distillation", f"{heightmaps.description}: {len(heightmaps)} heightmaps")
    net = prepare(model, spec, heightmaps, config)
    result.calib_batches = min(config.calib_images, len(heightmaps))
    with Bar(f"QAT fine-tune ({result.objective})", config.steps, show_progress) as bar:
        data = TuneData(heightmaps, transitions)
        result.losses = finetune(net, model, spec, config, data, lambda: bar.advance(1))
    info: Dict[str, Any] = {
        "edgeq_version": __version__,
        "source_sha256": ckpt.sha256,
        "qat": dict(
            asdict(config),
            objective=result.objective,
            data=result.data,
            loss_start=result.loss_start,
            loss_end=result.loss_end,
        ),
    }
    export_qdq_onnx(net, spec, out_path, info)
    result.onnx_path = str(out_path)
    result.png_path = str(write_loss_png(result, out_path.with_suffix(".qat.png")))
    summary = dict(
        asdict(result), loss_start=result.loss_start, loss_end=result.loss_end, config=asdict(config)
    )
    atomic_write_text(out_path.with_suffix(".qat.json"), json.dumps(summary, indent=2) + "\n")
    return result


def fidelity_after(
    checkpoint: Union[str, Path],
    out_path: Union[str, Path],
    reference: Optional[Union[str, Path]],
    heldout: int,
    seed: int,
    min_top1: Optional[float],
) -> Tuple[str, bool]:
    """Fidelity of the QAT file on held-out policy states, recorded (with the gate) in its metadata."""
    import onnx

    from ..quant.fidelity import CompareOptions, compare
    from ..quant.ptq import CalibrationOptions, fidelity_gate, gate_text, set_metadata
    from ..runtime.onnx_meta import read_spec

    out_path = Path(out_path)
    ref = Path(reference) if reference is not None else Path(checkpoint)
    cache = None if reference is not None else out_path.parent / "policy-states"
    report = compare(
        ref, out_path, CompareOptions(images=heldout, data="sim", seed=seed, cache_dir=cache), progress=True
    )
    gate = fidelity_gate(report, CalibrationOptions(min_top1=min_top1))
    spec, info = read_spec(out_path)
    info["fidelity"] = {k: getattr(report, k) for k in ("images", "top1", "near", "regret_p99", "source")}
    if gate is not None:
        info["fidelity_gate"] = gate
    proto = onnx.load(str(out_path))
    set_metadata(proto, spec, info)
    with atomic_path(out_path) as tmp:
        onnx.save(proto, str(tmp))
    text = report.describe() + ("\n" + gate_text(gate) if gate is not None else "")
    return text, gate is None or bool(gate["passed"])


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
        ax.plot(
            np.arange(k, len(y) + 1),
            np.convolve(y, np.ones(k) / k, mode="valid"),
            lw=1.6,
            label=f"mean of {k}",
        )
    ax.set_xlabel("QAT step")
    ax.set_ylabel("loss")
    ax.set_title(f"QAT fine-tune ({result.objective})", fontsize=10)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
