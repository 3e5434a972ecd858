"""`edgeq export`, `edgeq calibrate`, `edgeq compare`, `edgeq data synth`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .guard import DIR, data_path, guard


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


DATA_HELP = ("sim: policy states, rollouts of the fp32 model in the simulator (seeded; held-out streams never "
             "calibrate) | synth: synthetic tabletops | a policy-state .npz | a VPG log (its executed states) or .npz folder")


def calibrate_cmd(
    model: Path = typer.Argument(..., help="fp32 ONNX model from `edgeq export`."),
    images: int = typer.Option(1000, "--images", help="Heightmaps for calibration."),
    data: str = typer.Option("sim", "--data", help=DATA_HELP),
    method: str = typer.Option("percentile", "--method", help="Range method: minmax | entropy | percentile."),
    per_channel: bool = typer.Option(True, "--per-channel/--no-per-channel", help="Per-channel weight scales."),
    quantize_head: bool = typer.Option(False, "--quantize-head/--float-head", help="Quantize the final 1x1 head too."),
    target: str = typer.Option("tensorrt", "--target", help="tensorrt (int8 symmetric activations; also runs on ORT/OpenVINO) | cpu (uint8 activations: ORT/OpenVINO on x86)."),
    activations: Optional[str] = typer.Option(None, "--activations", help="Override the target's activation type: int8-sym | uint8."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random draw / calibration rollouts."),
    heldout: int = typer.Option(100, "--heldout", help="Held-out heightmaps for the fidelity report (0: skip)."),
    min_top1: Optional[float] = typer.Option(None, "--min-top1", help="Gate: exit 1 (file kept, marked failed) if top-1 agreement is below this fraction, e.g. 0.95."),
    max_regret_p99: Optional[float] = typer.Option(None, "--max-regret-p99", help="Gate: exit 1 if the regret p99 (share of the Q range) exceeds this, e.g. 0.01."),
    float_nodes: Optional[str] = typer.Option(None, "--float-nodes", help="Comma-separated Conv node names to keep in float (mixed precision)."),
    mixed: bool = typer.Option(False, "--mixed-precision", help="Search the fewest float layers meeting the gate (needs --min-top1 or --max-regret-p99)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="INT8 model [default: <model stem>.int8.onnx beside it]."),
) -> None:
    """INT8 static quantization (ONNX Runtime, QDQ) on heightmaps, then a decision-fidelity report."""
    from ..quant.calibrate import CalibrationOptions, calibrate, default_output

    guard(inputs=[model, data_path(data)], outputs={"-o": (output or default_output(model), ".onnx")}, seed=seed,
          counts={"--images": (images, 1, 10**6), "--heldout": (heldout, 0, 10**6)})
    opts = CalibrationOptions(
        images=images, method=method, per_channel=per_channel, quantize_head=quantize_head,
        activations=activations, seed=seed, heldout=heldout, target=target, min_top1=min_top1,
        max_regret_p99=max_regret_p99, float_nodes=tuple(n for n in (float_nodes or "").split(",") if n),
    )
    if mixed:
        from ..quant.mixed import search_cli

        result = search_cli(model, data, opts, output)
    else:
        result = calibrate(model, data, opts, output, progress=True)
    typer.echo(result.describe())
    if result.failed:
        raise typer.Exit(1)


def compare_cmd(
    a: Path = typer.Argument(..., help="Reference model (e.g. the fp32 ONNX)."),
    b: Path = typer.Argument(..., help="Model to compare (e.g. the int8 ONNX)."),
    images: int = typer.Option(100, "--images", help="Heightmaps to compare on."),
    data: str = typer.Option("sim", "--data", help=DATA_HELP.replace("never calibrate", "the same as calibrate's report")),
    seed: int = typer.Option(0, "--seed", help="Seed of the draw / of the held-out rollouts."),
    backend_a: Optional[str] = typer.Option(None, "--backend-a", help="Backend of A (any of `edgeq backends`) [default: ort for its precision]."),
    backend_b: Optional[str] = typer.Option(None, "--backend-b", help="Backend of B, e.g. openvino or trt-int8 [default: ort for its precision]."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the report as JSON."),
) -> None:
    """Decision fidelity of model B against model A: same actions? how much Q is lost? how close were the ties?"""
    from ..quant.fidelity import compare_cli

    guard(inputs=[a, b, data_path(data)], outputs={"--json": (json_path, ".json")}, seed=seed,
          counts={"--images": (images, 1, 10**6)})
    report = compare_cli(a, b, data, images, seed, json_path, backend_a, backend_b)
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
