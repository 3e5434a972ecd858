"""`edgeq export`, `edgeq calibrate`, `edgeq compare`, `edgeq data synth`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .guard import DIR, guard


def export_cmd(
    checkpoint: Path = typer.Argument(..., help="edgeq checkpoint (.pt) or VPG snapshot."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="ONNX file [default: export/<ckpt stem>.onnx]."),
    opset: int = typer.Option(17, "--opset", help="ONNX opset (TensorRT 8.5 on Jetson reads <= 17)."),
    exporter: str = typer.Option("torchscript", "--exporter", help="torch exporter: torchscript | dynamo."),
) -> None:
    """Export a checkpoint to ONNX: BatchNorm folded, dynamic batch, spec in metadata, parity-checked."""
    from ..export import default_output, export_onnx

    guard(inputs=[checkpoint], outputs={"-o": (output or default_output(checkpoint), ".onnx")})
    result = export_onnx(checkpoint, output, opset=opset, exporter=exporter)
    typer.echo(result.describe())


def calibrate_cmd(
    model: Path = typer.Argument(..., help="fp32 ONNX model from `edgeq export`."),
    images: int = typer.Option(1000, "--images", help="Heightmaps drawn at random for calibration."),
    data: Optional[Path] = typer.Option(None, "--data", help="VPG log folder or .npz folder [default: synthetic tabletops]."),
    method: str = typer.Option("percentile", "--method", help="Range method: minmax | entropy | percentile."),
    per_channel: bool = typer.Option(True, "--per-channel/--no-per-channel", help="Per-channel weight scales."),
    quantize_head: bool = typer.Option(False, "--quantize-head/--float-head", help="Quantize the final 1x1 head too."),
    activations: str = typer.Option("int8-sym", "--activations", help="Activation type: int8-sym (TensorRT) | uint8."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random draw of heightmaps."),
    heldout: int = typer.Option(100, "--heldout", help="Held-out heightmaps for the fidelity report (0: skip)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="INT8 model [default: <model stem>.int8.onnx beside it]."),
) -> None:
    """INT8 static quantization (ONNX Runtime, QDQ) on heightmaps, then a decision-fidelity report."""
    from ..quant.calibrate import CalibrationOptions, calibrate, default_output

    guard(inputs=[model, data], outputs={"-o": (output or default_output(model), ".onnx")}, seed=seed,
          counts={"--images": (images, 1, 10**6), "--heldout": (heldout, 0, 10**6)})
    opts = CalibrationOptions(
        images=images, method=method, per_channel=per_channel, quantize_head=quantize_head,
        activations=activations, seed=seed, heldout=heldout,
    )
    result = calibrate(model, data, opts, output, progress=True)
    typer.echo(result.describe())


def compare_cmd(
    a: Path = typer.Argument(..., help="Reference ONNX model (e.g. fp32)."),
    b: Path = typer.Argument(..., help="ONNX model to compare (e.g. int8)."),
    images: int = typer.Option(100, "--images", help="Heightmaps to compare on."),
    data: Optional[Path] = typer.Option(None, "--data", help="VPG log folder or .npz folder [default: synthetic tabletops]."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random draw of heightmaps."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the report as JSON."),
) -> None:
    """Decision fidelity of model B against model A: same actions? how much Q is lost?"""
    from ..quant.fidelity import compare_cli

    guard(inputs=[a, b, data], outputs={"--json": (json_path, ".json")}, seed=seed, counts={"--images": (images, 1, 10**6)})
    report = compare_cli(a, b, data, images, seed, json_path)
    typer.echo(report.describe())


def synth_cmd(
    n: int = typer.Option(..., "-n", help="Number of heightmaps."),
    output: Path = typer.Option(..., "-o", "--output", help="Folder to write."),
    seed: int = typer.Option(0, "--seed", help="Seed (scene i of seed s is always the same)."),
    fmt: str = typer.Option("npz", "--format", help="npz (one file per heightmap) | vpg (VPG log layout)."),
) -> None:
    """Render synthetic tabletop heightmaps (VPG's seven block shapes, 224x224 at 2 mm)."""
    from ..data.synth import write_synth

    guard(outputs={"-o": (output, DIR)}, seed=seed, counts={"-n": (n, 1, 10**7)})
    path = write_synth(output, n, seed, fmt, progress=True)
    typer.echo(f"wrote {n} synthetic heightmaps (seed {seed}, {fmt}) to {path}")


def register(app: typer.Typer) -> None:
    app.command("export")(export_cmd)
    app.command("calibrate")(calibrate_cmd)
    app.command("compare")(compare_cmd)
    data_app = typer.Typer(help="Heightmap data sets (calibration, evaluation).", no_args_is_help=True)
    data_app.command("synth")(synth_cmd)
    app.add_typer(data_app, name="data")
