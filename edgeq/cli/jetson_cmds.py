"""`edgeq build-engine` (TensorRT) and `edgeq qat` (quantization-aware fine-tuning)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .guard import guard


def build_engine_cmd(
    model: Path = typer.Argument(..., help="edgeq ONNX: fp32 (fp16 / implicit int8) or QDQ int8 (explicit int8)."),
    precision: str = typer.Option("fp16", "--precision", help="fp16 | int8."),
    int8_mode: Optional[str] = typer.Option(None, "--int8-mode", help="explicit (QDQ ONNX) | implicit (calibrator) [default: from the ONNX]."),
    calib_images: int = typer.Option(500, "--calib-images", help="Heightmaps for implicit INT8 calibration (paper: 500)."),
    calib_data: Optional[Path] = typer.Option(None, "--calib-data", help="VPG log folder or .npz folder [default: synthetic tabletops]."),
    dla: Optional[int] = typer.Option(None, "--dla", help="DLA core (Xavier NX: 0 or 1), GPU fallback; fp16 or implicit int8."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random draw of calibration heightmaps."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Engine [default: <model stem>.trt-<precision>.engine]."),
) -> None:
    """Build a TensorRT engine ON the target device (engines are device- and version-specific)."""
    from ..trt.build import build_engine_cli, describe_engine

    guard(inputs=[model, calib_data], outputs={"-o": (output, ".engine")}, seed=seed, counts={"--calib-images": (calib_images, 1, 10**6)})
    path, info = build_engine_cli(model, output, precision, int8_mode, calib_images, calib_data, dla, seed)
    typer.echo(describe_engine(path, info))


def qat_cmd(
    checkpoint: Path = typer.Argument(..., help="Trained FP32 edgeq checkpoint (.pt), FCN family."),
    steps: int = typer.Option(200, "--steps", help="Fine-tuning steps (paper: 200)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Heightmap folder: distillation to the FP32 Q maps."),
    sim: bool = typer.Option(False, "--sim", help="Simulator transitions of the FP32 policy: the trainer's loss."),
    lr: float = typer.Option(1e-5, "--lr", help="Adam learning rate."),
    calib_images: int = typer.Option(32, "--calib-images", help="Heightmaps that calibrate the activation ranges first."),
    transitions: int = typer.Option(32, "--transitions", help="Simulator actions to collect (--sim)."),
    activations: str = typer.Option("int8", "--activations", help="int8 (symmetric, TensorRT) | uint8 (affine)."),
    observer: str = typer.Option("freeze", "--observer", help="Activation ranges while fine-tuning: freeze | ema."),
    quantize_head: bool = typer.Option(False, "--quantize-head/--float-head", help="Quantize the 1x1 head too."),
    seed: int = typer.Option(0, "--seed", help="Seed of batches and simulator."),
    output: Path = typer.Option(..., "-o", "--output", help="QDQ ONNX to write (+ .qat.png, .qat.json)."),
) -> None:
    """Quantization-aware fine-tuning (fake quant, straight-through estimator) -> QDQ ONNX."""
    from ..qat.finetune import QATConfig, run_qat

    guard(inputs=[checkpoint, data], outputs={"-o": (output, ".onnx")}, seed=seed, counts={"--steps": (steps, 1, 10**7)})
    cfg = QATConfig(steps=steps, lr=lr, calib_images=calib_images, sim_transitions=transitions,
                    act_dtype=activations, observer=observer, quantize_head=quantize_head, seed=seed)
    result = run_qat(checkpoint, output, cfg, data, sim)
    typer.echo(f"wrote {result.onnx_path} (QDQ int8, {result.objective} on {result.data}); "
               f"loss {result.loss_start:.4g} -> {result.loss_end:.4g} over {len(result.losses)} steps; "
               f"curve {result.png_path}")


def register(app: typer.Typer) -> None:
    app.command("build-engine")(build_engine_cmd)
    app.command("qat")(qat_cmd)
