"""`edgeq build-engine` (TensorRT) and `edgeq qat` (quantization-aware fine-tuning)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..outputs import engine_files, sidecar
from .common import (
    finish,
    json_option,
    json_outputs,
    library_options,
    model_argument,
    output_option,
    seed_option,
)
from .guard import data_path, guard


def build_engine_cmd(
    model: Path = model_argument("edgeq ONNX: fp32 (fp16 / implicit int8) or QDQ int8 (explicit int8)."),
    precision: str = typer.Option("fp16", "--precision", help="fp16 | int8."),
    int8_mode: Optional[str] = typer.Option(
        None, "--int8-mode", help="explicit (QDQ ONNX) | implicit (calibrator) [default: from the ONNX]."
    ),
    calib_images: int = typer.Option(
        500, "--images", help="Heightmaps for implicit INT8 calibration (paper: 500)."
    ),
    calib_data: Optional[Path] = typer.Option(
        None,
        "--data",
        help="Implicit INT8 calibration heightmaps: a VPG log folder or .npz folder "
        "[default: synthetic tabletops].",
    ),
    dla: Optional[int] = typer.Option(
        None, "--dla", help="DLA core (Xavier NX: 0 or 1), GPU fallback; fp16 or implicit int8."
    ),
    seed: int = seed_option("Seed of the random draw of calibration heightmaps."),
    output: Optional[Path] = output_option("Engine [default: <model stem>.trt-<precision>.engine]."),
    json_path: Optional[Path] = json_option("the engine's build facts"),
    refine: Optional[int] = typer.Option(
        None,
        "--refine",
        help="Also build, beside the INT8 file, its float twin as an FP16 engine for 1..K rotations "
        "tuned for this many (e.g. 4), <twin stem>.trt-fp16.engine, and its cells graph as an fp32 "
        "engine (TF32 off) for 1..max crop blocks, <cells stem>.trt-fp32.engine: what the trt-int8 "
        "backend re-scores with.",
    ),
) -> None:
    """Build a TensorRT engine ON the target device (engines are device- and version-specific)."""
    from ..engine import build_engine_cli, default_engine_path, describe_engine
    from ..runtime.trt.build import EngineOptions
    from . import preflight

    engine = output or default_engine_path(model, precision)
    files = {  # what the build writes; with --refine also the twin's and cells graph's (below)
        **engine_files("-o", engine, calibration=precision == "int8"),
        **json_outputs(json_path),
    }
    guard(
        inputs=[model, calib_data],
        outputs=files,
        seed=seed,
        counts={"--images": (calib_images, 1, 10**6)},
    )
    from ..runtime.onnx_meta import read_spec
    from ..runtime.trt.build import resolve_int8_mode

    _, onnx_info = read_spec(
        model
    )  # the options against the file first: a bad pair needs no TensorRT to say so
    resolve_int8_mode(precision, int8_mode, str(onnx_info.get("precision", "fp32")), dla)
    twin = cells = None
    if refine is not None:
        from ..engine import cells_engine_plan, twin_engine_plan

        # a file without its twin or cells graph (or with other ones) is refused before the first build
        twin = twin_engine_plan(model, refine)
        cells = cells_engine_plan(model, refine)
        files.update(engine_files("the twin's engine", twin[1]))
        files.update(engine_files("the cells graph's engine", cells.engine_path if cells else None))
        graphs = [twin[0]] + ([cells.cells_graph] if cells is not None else [])
        guard(inputs=[model, calib_data] + graphs, outputs=files)  # all of them, before the first build
    preflight.library(
        "tensorrt", "edgeq build-engine"
    )  # the engine is built on the target, with its CUDA device
    preflight.library("polygraphy", "edgeq build-engine")
    options = EngineOptions(precision=precision, int8_mode=int8_mode, dla_core=dla)
    path, info = build_engine_cli(model, output, options, calib_data, calib_images, seed)
    text, data = describe_engine(path, info), {"engine": str(path), "info": info}
    if twin is not None:
        from ..engine import build_twin_engine

        tpath, tinfo = build_twin_engine(*twin)
        text += "\n" + describe_engine(tpath, tinfo)
        data["twin_engine"], data["twin_info"] = str(tpath), tinfo
        if cells is not None:
            from ..engine import build_cells_engine_cli

            cpath, cinfo = build_cells_engine_cli(cells)
            text += "\n" + describe_engine(cpath, cinfo)
            data["cells_engine"], data["cells_info"] = str(cpath), cinfo
        else:
            text += "\nno cells engine: the file has no cells rule (whole-rotation re-scoring only)"
    finish(text, data, json_path)


def qat_cmd(
    checkpoint: Path = typer.Argument(..., help="Trained FP32 edgeq checkpoint (.pt), FCN family."),
    steps: int = typer.Option(200, "--steps", help="Fine-tuning steps (paper: 200)."),
    distill: bool = typer.Option(
        False, "--distill", help="Distil the FP32 Q maps (+ margin term) on unlabeled heightmaps (--data)."
    ),
    data: Optional[str] = typer.Option(
        None,
        "--data",
        help="Distillation heightmaps: sim (policy states of the checkpoint) | a policy-state .npz | "
        "a heightmap folder [--distill default: sim].",
    ),
    sim: bool = typer.Option(
        False, "--sim", help="Simulator transitions of the FP32 policy: the trainer's loss (the paper's QAT)."
    ),
    states: int = typer.Option(
        1000,
        "--images",
        help="Heightmaps (policy states) rolled out for --data sim (old spelling: --states).",
    ),
    lr: float = typer.Option(1e-5, "--lr", help="Adam learning rate."),
    margin_weight: float = typer.Option(
        1.0,
        "--margin-weight",
        help="Distillation: weight of the term keeping the FP32 argmax on top (0: Huber only).",
    ),
    calib_images: int = typer.Option(
        32, "--calib-images", help="Heightmaps that calibrate the activation ranges first."
    ),
    transitions: int = typer.Option(32, "--transitions", help="Simulator actions to collect (--sim)."),
    activations: str = typer.Option(
        "int8", "--activations", help="int8 (symmetric, TensorRT) | uint8 (affine)."
    ),
    observer: str = typer.Option(
        "percentile", "--observer", help="Activation ranges: percentile | histogram | minmax."
    ),
    ema: bool = typer.Option(
        False, "--ema/--freeze", help="Track ranges by EMA while fine-tuning, or freeze them."
    ),
    quantize_head: bool = typer.Option(
        False, "--quantize-head/--float-head", help="Quantize the 1x1 head too."
    ),
    seed: int = seed_option("Seed of batches, simulator and held-out rollouts."),
    heldout: int = typer.Option(
        0, "--heldout", help="Held-out policy states for a fidelity report (0: none)."
    ),
    reference: Optional[Path] = typer.Option(
        None,
        "--reference",
        help="FP32 ONNX of the checkpoint: its held-out policy states (the ones calibrate uses) "
        "[default: the checkpoint on torch].",
    ),
    min_top1: Optional[float] = typer.Option(
        None,
        "--min-top1",
        help="Gate: exit 1 (file kept, marked failed) if top-1 agreement is below this fraction.",
    ),
    output: Path = output_option("QDQ ONNX to write (+ .qat.png, .qat.json).", ...),
    json_path: Optional[Path] = json_option("the result"),
) -> None:
    """Quantization-aware fine-tuning (torch fake quant, straight-through estimator) -> QDQ ONNX."""
    from ..qat.finetune import QATConfig, fidelity_after, run_qat
    from . import preflight

    guard(
        inputs=[checkpoint, data_path(data)],
        outputs={  # and beside -o: its loss curve and summary (edgeq.qat.finetune.run_qat)
            "-o": (output, ".onnx"),
            **sidecar("-o", output, "the loss curve", lambda p: p.with_suffix(".qat.png"), ".png"),
            **sidecar("-o", output, "the QAT summary", lambda p: p.with_suffix(".qat.json"), ".json"),
            **json_outputs(json_path),
        },
        seed=seed,
        counts={"--steps": (steps, 1, 10**7)},
    )
    preflight.library("torch", "edgeq qat")
    if distill and data is None:
        data = preflight.data_source(None, [reference or checkpoint], note=lambda m: typer.echo(m, err=True))
    if sim or data == "sim":
        preflight.library("pybullet", "edgeq qat (" + ("--sim" if sim else "--data sim") + ")")
    cfg = library_options(
        QATConfig,
        locals(),
        sim_transitions=transitions,
        act_dtype=activations,
        margin_weight=margin_weight if distill else 0.0,
    )
    result = run_qat(checkpoint, output, cfg, data, sim)
    text = (
        f"wrote {result.onnx_path} (QDQ int8, {result.objective} on {result.data}); "
        f"loss {result.loss_start:.4g} -> {result.loss_end:.4g} over {len(result.losses)} steps; "
        f"curve {result.png_path}"
    )
    data_out = {
        "onnx": str(result.onnx_path),
        "objective": result.objective,
        "data": str(result.data),
        "loss_start": result.loss_start,
        "loss_end": result.loss_end,
        "steps": len(result.losses),
        "curve": str(result.png_path),
    }
    passed = True
    if heldout or min_top1 is not None:
        fid, passed = fidelity_after(checkpoint, output, reference, heldout or 100, seed, min_top1)
        text += "\n" + fid
        data_out.update(fidelity=fid, passed=passed)
    finish(text, data_out, json_path)
    if not passed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("build-engine")(build_engine_cmd)
    app.command("qat")(qat_cmd)
