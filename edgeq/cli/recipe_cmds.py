"""`edgeq run RECIPE.yaml`: a deployment pipeline (export -> calibrate -> bench -> evaluate) from one file."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from .common import json_option, output_option, progress_option


def run_cmd(
    recipe: Path = typer.Argument(
        ..., help="Recipe YAML (see examples/quickstart.yaml); its paths are relative to it."
    ),
    progress: bool = progress_option("Show progress on stderr."),
    output: Optional[Path] = output_option(
        "Also write the summary here: .json, or .txt/.md/.log (the printed results)."
    ),
    json_path: Optional[Path] = json_option(
        text="Also write the JSON summary here (- : on stdout) [always: the recipe's summary file]."
    ),
) -> None:
    """Run a recipe's stages in order, print each result, write one JSON summary."""
    from ..recipe import run_recipe
    from .common import finish, report_outputs
    from .guard import guard

    guard(inputs=[recipe], outputs=report_outputs(output, json_path))
    printed = []

    def echo(line: str) -> None:
        printed.append(line)
        if json_path is None or str(json_path) != "-":
            typer.echo(line)
        else:
            typer.echo(line, err=True)

    summary = run_recipe(recipe, echo=echo, progress=progress, checks=stage_checks())
    if output is not None or json_path is not None:
        finish(
            "\n".join(printed) if output is not None and output.suffix != ".json" else "",
            summary,
            json_path,
            output,
        )


def stage_checks() -> Any:
    """The checks ``edgeq calibrate`` and ``edgeq bench`` make before their first unit of work,
    lent to the recipe's stages (:class:`edgeq.recipe.StageChecks`)."""
    from ..recipe import StageChecks
    from . import preflight
    from .export_cmds import check_calibrate

    def calibrate_data(model: Path, data: Optional[str], options: Any) -> str:
        return check_calibrate(model, data, options.images, options.heldout)

    return StageChecks(calibrate_data=calibrate_data, bench_backends=preflight.backends)


def register(app: typer.Typer) -> None:
    app.command("run")(run_cmd)
