"""`edgeq run RECIPE.yaml`: a deployment pipeline (export -> calibrate -> bench -> evaluate) from one file."""

from __future__ import annotations

from pathlib import Path

import typer


def run_cmd(
    recipe: Path = typer.Argument(..., help="Recipe YAML (see examples/quickstart.yaml); its paths are relative to it."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars on stderr."),
) -> None:
    """Run a recipe's stages in order, print each result, write one JSON summary."""
    from ..recipe import run_recipe

    run_recipe(recipe, echo=typer.echo, progress=progress)


def register(app: typer.Typer) -> None:
    app.command("run")(run_cmd)
