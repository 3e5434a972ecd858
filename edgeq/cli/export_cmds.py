"""`edgeq export`, `edgeq calibrate`, `edgeq compare`, `edgeq data synth`."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import typer

from .common import (
    finish,
    json_option,
    json_outputs,
    library_options,
    output_option,
    refine_option,
    report_option,
    report_outputs,
    seed_option,
)
from .guard import DIR, data_path, guard

Outcome = Tuple[str, Dict[str, Any], Optional[Path]]


def export_cmd(
    checkpoint: Path = typer.Argument(..., help="edgeq checkpoint (.pt) or VPG snapshot."),
    output: Optional[Path] = output_option("ONNX file [default: export/<ckpt stem>.onnx]."),
    opset: int = typer.Option(17, "--opset", help="ONNX opset (TensorRT 8.5 on Jetson reads <= 17)."),
    exporter: str = typer.Option("torchscript", "--exporter", help="torch exporter: torchscript | dynamo."),
    json_path: Optional[Path] = json_option("what was made (path, spec, parity, ops)"),
) -> None:
    """Export a checkpoint to ONNX: BatchNorm folded, dynamic batch, spec in metadata, parity-checked."""
    from ..export import default_output
    from . import preflight

    guard(
        inputs=[checkpoint],
        outputs={
            "-o": (output or default_output(checkpoint), ".onnx"),
            **json_outputs(json_path),
        },
    )
    preflight.library("onnx", "edgeq export")
    text, result, _ = run_export(checkpoint, output=output, opset=opset, exporter=exporter)
    finish(text, result, json_path)


def run_export(
    checkpoint: Path, output: Optional[Path] = None, opset: int = 17, exporter: str = "torchscript"
) -> Outcome:
    """``edgeq export`` (and the recipe's export stage): (text, JSON result, the ONNX made)."""
    from ..export import export_onnx
    from ..export.onnx_export import result_dict

    r = export_onnx(checkpoint, output, opset=opset, exporter=exporter)
    return r.describe(), result_dict(r), Path(r.path)


DATA_HELP = (
    "sim: policy states, rollouts of the fp32 model in the simulator (seeded; held-out streams never "
    "calibrate) | synth: synthetic tabletops | a policy-state .npz | a VPG log (its executed states) or "
    ".npz folder [default: sim; synth where the simulator is not installed]"
)


def calibrate_cmd(
    model: Path = typer.Argument(..., help="fp32 ONNX model from `edgeq export`."),
    images: int = typer.Option(1000, "--images", help="Heightmaps for calibration."),
    data: Optional[str] = typer.Option(None, "--data", help=DATA_HELP),
    method: str = typer.Option(
        "minmax",
        "--method",
        help="Range method: minmax (keeps the largest activations, where the best Q lies) | entropy | "
        "percentile (clips the top 0.001 %).",
    ),
    per_channel: bool = typer.Option(
        True, "--per-channel/--no-per-channel", help="Per-channel weight scales."
    ),
    quantize_head: bool = typer.Option(
        False, "--quantize-head/--float-head", help="Quantize the final 1x1 head too."
    ),
    target: str = typer.Option(
        "tensorrt",
        "--target",
        help="tensorrt (int8 symmetric activations; also runs on ORT/OpenVINO) | cpu (uint8 activations: "
        "ORT/OpenVINO on x86).",
    ),
    activations: Optional[str] = typer.Option(
        None, "--activations", help="Override the target's activation type: int8-sym | uint8."
    ),
    seed: int = seed_option("Seed of the random draw / calibration rollouts."),
    heldout: int = typer.Option(
        200,
        "--heldout",
        help="Held-out heightmaps for the fidelity report and the refine bounds (0: skip); 200 make the "
        "default coverage's bound the largest pixel gap, about 400 make it a steadier quantile.",
    ),
    min_top1: Optional[float] = typer.Option(
        None,
        "--min-top1",
        help="Gate: exit 1 (file kept, marked failed) if top-1 agreement is below this fraction, e.g. 0.95.",
    ),
    max_regret_p99: Optional[float] = typer.Option(
        None,
        "--max-regret-p99",
        help="Gate: exit 1 if the regret p99 (share of the Q range) exceeds this, e.g. 0.01.",
    ),
    float_nodes: Optional[str] = typer.Option(
        None, "--float-nodes", help="Comma-separated Conv node names to keep in float (mixed precision)."
    ),
    mixed: bool = typer.Option(
        False,
        "--mixed-precision",
        help="Search the fewest float layers meeting the gate (needs --min-top1 or --max-regret-p99).",
    ),
    refine: str = typer.Option(
        "auto",
        "--refine",
        help="Name the fp32 model as the INT8 file's float twin (copied beside the output if elsewhere, "
        "with its cells graph): auto (run time re-scores the cells under the pixels within the pixel "
        "bound measured on the held-out states, or whole rotations where the network's receptive field "
        "is not local), k (the k best rotations by default), or 0 (plain INT8, no twin).",
    ),
    reduce_range: bool = typer.Option(
        True,
        "--weights-7bit/--weights-8bit",
        help="7-bit weights [-64, 64] (default): the same INT8 arithmetic, hence the same decisions, on "
        "every CPU class (AVX2 without VNNI saturates 8-bit u8 x s8 pair sums); 8-bit: finer weights "
        "where the CPU sums in int32 (VNNI, AMX, ARM, TensorRT).",
    ),
    refine_coverage: float = typer.Option(
        0.995,  # edgeq.runtime.refine.DEFAULT_COVERAGE (not imported: --help stays light)
        "--refine-coverage",
        help="Refinement's coverage: the fp32 decision's pixel (cells) or rotation (rotations "
        "adaptive) is re-scored with at least this probability (conformal quantile of the held-out "
        "states' INT8 gaps and ranks); higher re-scores more.",
    ),
    draft: Optional[Path] = typer.Option(
        None,
        "--draft",
        help="A draft network of the model's geometry (edgeq distill, then edgeq export; fp32 or INT8): "
        "write the model's draft file (<model stem>.draft.onnx) instead of an INT8 file, its refine "
        "rules fitted on the held-out states; Runtime(model, refine='draft') runs it.",
    ),
    output: Optional[Path] = output_option("INT8 model [default: <model stem>.int8.onnx beside it]."),
    json_path: Optional[Path] = json_option("the result (file, calibration, fidelity)"),
) -> None:
    """INT8 static quantization (ONNX Runtime, QDQ) on heightmaps, then a decision-fidelity report."""
    from ..quant.ptq import default_draft_output, default_output
    from ..quant.run import calibrate_outputs

    if draft is not None and mixed:
        from ..errors import EdgeqError

        raise EdgeqError(
            "--mixed-precision searches an INT8 file's float layers and --draft writes none: give one"
        )
    target_file = output or (default_draft_output(model) if draft is not None else default_output(model))
    guard(
        inputs=[model, data_path(data), draft],
        outputs={
            **calibrate_outputs(model, target_file, refine),
            **json_outputs(json_path),
        },
        seed=seed,
        counts={"--images": (images, 1, 10**6), "--heldout": (heldout, 0, 10**6)},
    )
    from ..progress import enabled
    from ..quant.ptq import CalibrationOptions
    from ..quant.run import run_calibrate

    nodes = tuple(n for n in (float_nodes or "").split(",") if n)
    options = library_options(
        CalibrationOptions, locals(), float_nodes=nodes, draft=None if draft is None else str(draft)
    )
    data = check_calibrate(model, data, images, heldout)
    text, result, _, failed = run_calibrate(model, data, options, output, mixed=mixed, progress=enabled())
    finish(text, result, json_path)
    if failed:
        raise typer.Exit(1)


def check_calibrate(model: Path, data: Optional[str], images: int, heldout: int) -> str:
    """Before the first rollout: onnx, the data source (and the simulator for sim), disk for the states."""
    from . import preflight

    preflight.library("onnx", "edgeq calibrate")
    data = preflight.data_source(data, [model], note=lambda m: typer.echo(m, err=True))
    if data == "sim":
        preflight.heightmaps_space(
            Path(model).parent / "policy-states", images + heldout, "caching the policy states"
        )
    return data


def compare_cmd(
    a: Path = typer.Argument(..., help="Reference model (e.g. the fp32 ONNX)."),
    b: Path = typer.Argument(..., help="Model to compare (e.g. the int8 ONNX)."),
    images: int = typer.Option(100, "--images", help="Heightmaps to compare on."),
    data: Optional[str] = typer.Option(
        None, "--data", help=DATA_HELP.replace("never calibrate", "the same as calibrate's report")
    ),
    seed: int = seed_option("Seed of the draw / of the held-out rollouts."),
    backend_a: Optional[str] = typer.Option(
        None, "--backend-a", help="Backend of A (any of `edgeq backends`) [default: ort for its precision]."
    ),
    backend_b: Optional[str] = typer.Option(
        None, "--backend-b", help="Backend of B, e.g. openvino or trt-int8 [default: ort for its precision]."
    ),
    output: Optional[Path] = report_option(),
    json_path: Optional[Path] = json_option(text="Also write the report as JSON (- : on stdout)."),
    refine: str = refine_option(),
) -> None:
    """Decision fidelity of model B against model A: same actions? how much Q is lost? how close were
    the ties?"""
    from ..quant.fidelity import CompareOptions, compare
    from . import preflight

    guard(
        inputs=[a, b, data_path(data)],
        outputs=report_outputs(output, json_path),
        seed=seed,
        counts={"--images": (images, 1, 10**6)},
    )
    preflight.backends([x for x in (backend_a, backend_b) if x])
    data = preflight.data_source(data, [a], note=lambda m: typer.echo(m, err=True))
    if data == "sim":
        preflight.heightmaps_space(Path(a).parent / "policy-states", images, "caching the policy states")
    from ..progress import enabled

    options = library_options(CompareOptions, locals())
    report = compare(a, b, options, enabled())
    finish(report.describe(), report.to_dict(), json_path, output)


def synth_cmd(
    images: int = typer.Option(..., "--images", help="Number of heightmaps (old spelling: -n)."),
    output: Path = output_option("Folder to write.", ...),
    seed: int = seed_option("Seed (scene i of seed s is always the same)."),
    fmt: str = typer.Option("npz", "--format", help="npz (one file per heightmap) | vpg (VPG log layout)."),
    json_path: Optional[Path] = json_option(),
) -> None:
    """Render synthetic tabletop heightmaps (VPG's seven block shapes, 224x224 at 2 mm)."""
    from ..data.synth import write_synth
    from ..progress import enabled
    from . import preflight

    guard(
        outputs={"-o": (output, DIR), **json_outputs(json_path)},
        seed=seed,
        counts={"--images": (images, 1, 10**7)},
    )
    preflight.heightmaps_space(output, images, f"{images} heightmaps")
    path = write_synth(output, images, seed, fmt, progress=enabled())
    finish(
        f"wrote {images} synthetic heightmaps (seed {seed}, {fmt}) to {path}",
        {"folder": str(path), "images": images, "seed": seed, "format": fmt},
        json_path,
    )


def register(app: typer.Typer) -> None:
    app.command("export")(export_cmd)
    app.command("calibrate")(calibrate_cmd)
    app.command("compare")(compare_cmd)
    data_app = typer.Typer(help="Heightmap data sets (calibration, evaluation).", no_args_is_help=True)
    data_app.command("synth")(synth_cmd)
    app.add_typer(data_app, name="data")
