"""`edgeq info`, `edgeq init`, `edgeq models`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

import typer

from .common import (
    finish,
    json_option,
    json_outputs,
    output_option,
    report_option,
    report_outputs,
    seed_option,
)
from .guard import guard


def _facts_dict(f: Any) -> Dict[str, Any]:
    from dataclasses import asdict

    d = asdict(f)
    d["macs_per_step"] = f.macs_per_step
    return d


def info_cmd(
    model: Optional[str] = typer.Argument(None, help="Zoo model name or checkpoint file."),
    all_: bool = typer.Option(False, "--all", help="Table 1 reproduction: every zoo model."),
    output: Optional[Path] = report_option(),
    json_path: Optional[Path] = json_option("the counts"),
) -> None:
    """Params and MACs (per image and per 16-rotation step) of a model."""
    from ..errors import EdgeqError
    from ..models.facts import facts, format_facts, format_table1, table1

    guard(outputs=report_outputs(output, json_path))
    if all_:
        rows = table1()
        finish(format_table1(rows), {"models": [_facts_dict(f) for f in rows]}, json_path, output)
        return
    if model is None:
        raise EdgeqError("give a zoo model name or checkpoint file, or --all")
    f = facts(model)
    finish(format_facts(f), _facts_dict(f), json_path, output)


def init_cmd(
    arch: str = typer.Option("fcn-160-4l", "--arch", help="Zoo model name (see `edgeq models`)."),
    output: Path = output_option("Checkpoint file to write (.pt).", ...),
    seed: int = seed_option("Seed of the initial weights."),
    json_path: Optional[Path] = json_option(),
) -> None:
    """Write an initial-weights checkpoint, to try the toolchain before training."""
    from ..models.checkpoint import init_checkpoint

    guard(outputs={"-o": (output, ".pt"), **json_outputs(json_path)}, seed=seed)
    path = init_checkpoint(output, arch, seed)
    finish(
        f"wrote {path} ({arch}, initial weights, seed {seed})",
        {"path": str(path), "arch": arch, "seed": seed},
        json_path,
    )


def models_cmd(
    output: Optional[Path] = report_option("the list"),
    json_path: Optional[Path] = json_option("the zoo"),
) -> None:
    """List the zoo models."""
    from ..models import list_models, model_info

    guard(outputs=report_outputs(output, json_path))
    names = list_models()
    w = max(len(n) for n in names)  # the name column: the longest name
    finish(
        "\n".join(f"{n:<{w}} {model_info(n).description}" for n in names),
        {"models": [{"name": n, "description": model_info(n).description} for n in names]},
        json_path,
        output,
    )


def register(app: typer.Typer) -> None:
    app.command("info")(info_cmd)
    app.command("init")(init_cmd)
    app.command("models")(models_cmd)
