"""`edgeq sweep STUDY.yaml` (a study on Ray Tune) and `edgeq sweep report STUDY_DIR` (its table and
curves)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import json_option, output_option, plot_option, progress_option
from .guard import DIR, guard


def sweep_cmd(
    target: str = typer.Argument(
        ...,
        metavar="STUDY.yaml | report",
        help="The study file to run, or `report` followed by a study folder.",
    ),
    study_dir: Optional[Path] = typer.Argument(
        None, metavar="[STUDY_DIR]", help="With `report`: the study folder."
    ),
    output: Optional[Path] = output_option(
        "Run: the study folder (default: the study's `output`, else studies/<name> beside the file). "
        "Report: the table (default STUDY_DIR/report.md)."
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the study in its folder: finished trials are kept, "
        "unfinished ones continue from their last checkpoint.",
    ),
    address: Optional[str] = typer.Option(
        None, "--address", help="Join a Ray cluster (auto, ray://HOST:10001) instead of starting Ray here."
    ),
    cpus: Optional[int] = typer.Option(
        None, "--cpus", help="CPUs of the embedded Ray (default: the usable cores)."
    ),
    json_path: Optional[Path] = json_option(text="Report: the JSON (default STUDY_DIR/report.json)."),
    plot: Optional[Path] = plot_option("Report: the training curves PNG (default STUDY_DIR/report.png)."),
    progress: bool = progress_option("Print a line per trial as it goes."),
) -> None:
    """Train, evaluate, quantize and compare every trial of a study on Ray Tune; or write its report."""
    from ..errors import EdgeqError

    if target == "report":
        if study_dir is None:
            raise EdgeqError("edgeq sweep report needs STUDY_DIR, the folder `edgeq sweep` wrote")
        if resume or address or cpus is not None:
            raise EdgeqError("--resume, --address and --cpus apply to running a study, not to its report")
        table = output or study_dir / "report.md"
        jpath = json_path or study_dir / "report.json"
        png = plot or study_dir / "report.png"
        from ..sweep.report import format_table, report_inputs, write_report

        guard(
            records=report_inputs(study_dir),  # a bad trial record is skipped with a note
            outputs={"-o": (table, ".md"), "--json": (jpath, ".json"), "--plot": (png, ".png")},
        )
        r = write_report(study_dir, table, jpath, png)
        for note in r["report"].get("notes", []):
            typer.echo(f"note: {note}", err=True)
        typer.echo(format_table(r["report"]).rstrip())
        typer.echo(
            f"wrote {r['table']}, {r['json']}"
            + (f", {r['plot']}" if r["plot"] else " (no training logs to plot)")
        )
        return
    if study_dir is not None:
        raise EdgeqError(
            f"unexpected argument '{study_dir}'; run a study with `edgeq sweep STUDY.yaml`, "
            "report one with `edgeq sweep report STUDY_DIR`"
        )
    if json_path is not None or plot is not None:
        raise EdgeqError(
            "--json and --plot apply to `edgeq sweep report`; a study writes its report into its folder"
        )
    from ..sweep.study import load_study

    study = load_study(Path(target), output)
    reads = [("the study file", study.path)]
    if "data" in study.stages.get("calibrate", {}):
        reads.append(("calibrate.data", study.stages["calibrate"]["data"]))
    guard(inputs=reads, outputs={"-o": (study.output, DIR)}, counts={"--cpus": (cpus, 1, 4096)})
    from ..sweep.tuner import import_ray, run_study

    import_ray()  # one line naming edgeq[sweep] before anything is written
    summary = run_study(study, resume=resume, address=address, cpus=cpus, echo=typer.echo, progress=progress)
    if summary["errors"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep_cmd)
