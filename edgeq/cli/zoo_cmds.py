"""`edgeq info`, `edgeq init`, `edgeq models`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .guard import guard


def info_cmd(
    model: Optional[str] = typer.Argument(None, help="Zoo model name or checkpoint file."),
    all_: bool = typer.Option(False, "--all", help="Table 1 reproduction: every zoo model."),
) -> None:
    """Params and MACs (per image and per 16-rotation step) of a model."""
    from ..errors import EdgeqError
    from ..models.facts import facts, format_facts, format_table1

    if all_:
        typer.echo(format_table1())
        return
    if model is None:
        raise EdgeqError("give a zoo model name or checkpoint file, or --all")
    typer.echo(format_facts(facts(model)))


def init_cmd(
    arch: str = typer.Option("fcn-160-4l", "--arch", help="Zoo model name (see `edgeq models`)."),
    output: Path = typer.Option(..., "-o", "--output", help="Checkpoint file to write (.pt)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial weights."),
) -> None:
    """Write an initial-weights checkpoint, to try the toolchain before training."""
    from ..models.checkpoint import init_checkpoint

    guard(outputs={"-o": (output, ".pt")}, seed=seed)
    path = init_checkpoint(output, arch, seed)
    typer.echo(f"wrote {path} ({arch}, initial weights, seed {seed})")


def models_cmd() -> None:
    """List the zoo models."""
    from ..models import list_models, model_info

    for name in list_models():
        typer.echo(f"{name:<12} {model_info(name).description}")


def register(app: typer.Typer) -> None:
    app.command("info")(info_cmd)
    app.command("init")(init_cmd)
    app.command("models")(models_cmd)
