"""`edgeq distill`: a narrow draft FCN trained on a policy's own Q maps (edgeq.train.distill)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import (
    finish,
    json_option,
    json_outputs,
    library_options,
    output_option,
    seed_option,
    threads_option,
)
from .guard import guard


def distill_cmd(
    policy: Path = typer.Argument(..., help="The policy's fp32 ONNX file (edgeq export)."),
    arch: str = typer.Option(
        ..., "--arch", help="Zoo model of the draft, same input size as the policy (e.g. fcn-160-4l-w4)."
    ),
    output: Path = output_option("The draft checkpoint to write (.pt).", ...),
    images: int = typer.Option(
        1000, "--images", help="Training states of the seed's stream (calibrate's set, the same cache)."
    ),
    epochs: int = typer.Option(30, "--epochs", help="Passes over the training states."),
    batch_states: int = typer.Option(
        4, "--batch-states", help="States per step (each with all its rotations)."
    ),
    lr: float = typer.Option(1e-3, "--lr", help="Adam's peak learning rate (cosine to 0)."),
    seed: int = seed_option("Seed of the state stream, the weights and the order (0 .. 99999)."),
    loss: str = typer.Option(
        "mse",
        "--loss",
        help="mse: fit every Q value alike (measured the tighter bound); top: weight the cells near the "
        "top and the draft's ranking of the policy's best cell.",
    ),
    top_weight: float = typer.Option(4.0, "--top-weight", help="top: extra weight near the best cell."),
    top_tau: float = typer.Option(0.05, "--top-tau", help="top: Q distance to the best that is 'near'."),
    rank_weight: float = typer.Option(1.0, "--rank-weight", help="top: weight of the ranking term."),
    scenes: str = typer.Option("random", "--scenes", help="Policy-state scenes: random or scenarios."),
    threads: Optional[int] = threads_option("torch and ORT threads (default: theirs)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run of this output."),
    json_path: Optional[Path] = json_option(),
) -> None:
    """Train a draft FCN to reproduce POLICY's coarse Q maps on its own calibration states."""
    from .. import progress
    from ..train.distill import DistillOptions, distill
    from . import preflight

    guard(
        inputs=[policy],
        outputs={"-o": (output, ".pt"), **json_outputs(json_path)},
        seed=seed,
    )
    options = library_options(DistillOptions, locals())
    options.check()
    preflight.library("torch", "edgeq distill")
    preflight.library("matplotlib", "edgeq distill (the loss plot)")
    preflight.space(
        output.parent,
        images * 16 * 2 * 20 * 20 * 4 + 8 * 2**20,
        f"the teacher Q maps of {images} states and the draft's checkpoints",
    )
    r = distill(policy, arch, output, options, progress=progress.enabled())
    last = r.history[-1] if r.history else {}
    lines = [f"wrote {r.output} ({arch}, {len(r.history)} epochs on {r.train_states} states)"]
    if "val_gap" in last:
        lines.append(
            f"validation ({r.val_states} states): top-cell gap {last['val_gap']:.4f} Q, argmax agreement "
            f"{100 * last['val_agree']:.1f}%"
        )
    lines.append(f"log: {r.files.log}; plot: {r.files.plot}; teacher Q maps: {r.teacher}")
    finish(
        "\n".join(lines),
        {
            "output": str(r.output),
            "arch": arch,
            "log": str(r.files.log),
            "plot": str(r.files.plot),
            "teacher": str(r.teacher),
            "teacher_computed": r.teacher_computed,
            "train_states": r.train_states,
            "val_states": r.val_states,
            "history": r.history,
        },
        json_path,
    )


def register(app: typer.Typer) -> None:
    app.command("distill")(distill_cmd)
