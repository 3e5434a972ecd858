"""Measure decision fidelity over quantization settings, to choose :func:`calibrate`'s defaults.

Grid: range method x activation type x per-channel weights x head (float or quantized). Each
method and activation type is calibrated once (ORT's calibration cache), so ranges are the same
across the other settings; the fp32 reference outputs on the held-out heightmaps are computed once. Prints a
markdown table (docs/quantization.md holds the measured one)::

    python -m edgeq.quant.sweep MODEL.onnx --images 200 --heldout 100 [--data DIR] [--seed 0]

Latency is the mean ONNX Runtime time of one K-rotation batch on this machine, measured inside
the fidelity loop: a rough figure (busy shared CPUs), not a benchmark.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization.shape_inference import quant_pre_process

from ..progress import progress_bar
from ..runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor
from .calibrate import (
    METHODS,
    CalibrationOptions,
    HeightmapCalibrationReader,
    head_nodes,
    quantize_qdq,
    resolve_source,
)
from .fidelity import FidelityReport, ImageStats, image_stats, summarize


@dataclass(frozen=True)
class SweepRow:
    options: CalibrationOptions
    report: FidelityReport
    ms_per_step: float
    calib_seconds: float


def sweep(
    model: Union[str, Path],
    data: Optional[Union[str, Path]] = None,
    images: int = 200,
    heldout: int = 100,
    seed: int = 0,
    grid: Optional[Sequence[Tuple[str, str, bool, bool]]] = None,
    progress: bool = True,
) -> List[SweepRow]:
    """Quantize ``model`` with every setting of ``grid`` (default :func:`default_grid`) against fp32."""
    spec, info = read_spec(model)
    source = resolve_source(data, spec, images + heldout, seed)
    calib_idx, held_idx = source.split(images, heldout, seed)
    pre, post = Preprocessor(spec), Postprocessor(spec)
    name_in = info.get("input_name", INPUT_NAME)
    name_out = info.get("output_name", OUTPUT_NAME)
    fp32 = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    ref, depths = [], []
    with progress_bar("fp32 reference", len(held_idx), progress) as advance:
        for i in held_idx:
            color, depth = source.check(i, spec.heightmap_size)
            ref.append(fp32.run([name_out], {name_in: pre(color, depth)})[0])
            depths.append(depth)
            advance(1)
    rows: List[SweepRow] = []
    with tempfile.TemporaryDirectory(prefix="edgeq-sweep-") as tmp:
        tmpdir = Path(tmp)
        pre_path = tmpdir / "pre.onnx"
        with contextlib.redirect_stdout(io.StringIO()):
            quant_pre_process(str(model), str(pre_path))
        heads = head_nodes(onnx.load(str(pre_path)))
        for method, act, per_channel, quantize_head in grid or default_grid():
            cache = tmpdir / f"{method}-{act}.ranges.json"
            opts = CalibrationOptions(images, method, per_channel, quantize_head, act, seed, heldout)
            out = tmpdir / "q.onnx"
            t0 = time.perf_counter()
            with progress_bar(f"calibrating {method}", len(calib_idx), progress and not cache.exists()) as advance:
                reader = HeightmapCalibrationReader(source, calib_idx, spec, name_in, advance)
                quantize_qdq(pre_path, out, reader, opts, [] if quantize_head else heads, cache)
            calib_s = time.perf_counter() - t0
            sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
            stats: List[ImageStats] = []
            spent = 0.0
            label = f"{method} {act} pc={per_channel} head={'int8' if quantize_head else 'fp32'}"
            with progress_bar(label, len(held_idx), progress) as advance:
                for i, out_a, depth in zip(held_idx, ref, depths):
                    x = pre(*source.check(i, spec.heightmap_size))
                    t1 = time.perf_counter()
                    out_b = sess.run([name_out], {name_in: x})[0]
                    spent += time.perf_counter() - t1
                    stats.append(image_stats(post, depth, out_a, out_b))
                    advance(1)
            report = summarize(str(model), label, source.description, stats)
            rows.append(SweepRow(opts, report, 1000 * spent / max(len(held_idx), 1), calib_s))
    return rows


def default_grid() -> List[Tuple[str, str, bool, bool]]:
    """(method, activations, per_channel, quantize_head): method x per-channel x head with TensorRT's
    symmetric int8 activations, then asymmetric uint8 activations for min-max."""
    grid = [(m, "int8-sym", pc, qh) for m in METHODS for pc in (True, False) for qh in (False, True)]
    grid += [("minmax", "uint8", True, qh) for qh in (False, True)]
    return grid


def markdown(rows: List[SweepRow], fp32_ms: Optional[float] = None) -> str:
    """The sweep as a markdown table, best top-1 agreement first within each method."""
    head = (
        "| method | activations | per-channel | head | top-1 % | near % | regret mean | regret p95 | "
        "\\|dQ\\| mean % of range | ms / 16-batch |\n|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        o, f = r.options, r.report
        lines.append(
            f"| {o.method} | {o.activations} | {'on' if o.per_channel else 'off'} | "
            f"{'int8' if o.quantize_head else 'float'} | {100 * f.top1:.1f} | {100 * f.near:.1f} | "
            f"{f.regret_mean:.4f} | {f.regret_p95:.4f} | {100 * f.q_rel_mean:.2f} | {r.ms_per_step:.0f} |"
        )
    if fp32_ms is not None:
        lines.append(f"\nfp32 reference: {fp32_ms:.0f} ms / 16-batch on the same machine.")
    return "\n".join(lines)


def _fp32_ms(model: Path, spec_input: int, k: int, repeats: int = 5) -> float:
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    x = np.zeros((k, 4, spec_input, spec_input), dtype=np.float32)
    sess.run(None, {sess.get_inputs()[0].name: x})
    t0 = time.perf_counter()
    for _ in range(repeats):
        sess.run(None, {sess.get_inputs()[0].name: x})
    return 1000 * (time.perf_counter() - t0) / repeats


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(prog="python -m edgeq.quant.sweep", description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path)
    p.add_argument("--images", type=int, default=200)
    p.add_argument("--heldout", type=int, default=100)
    p.add_argument("--data", type=Path, default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    rows = sweep(args.model, args.data, args.images, args.heldout, args.seed)
    spec, _ = read_spec(args.model)
    print(markdown(rows, _fp32_ms(args.model, spec.input_size, spec.num_rotations)))
    print(f"\n{len(rows)} settings, {args.images} calibration + {args.heldout} held-out heightmaps "
          f"({rows[0].report.source}), {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
