"""Measure decision fidelity and speed over quantization settings, to choose the defaults.

Rows: calibration data (policy states ``sim`` / ``synth`` / a folder) x range method x activation
type x float layers. Every row is measured against the same fp32 decisions on the same held-out
policy states (the ``sim`` held-out stream, never calibration states); ranges are computed once
per (data, method, activations). Prints a markdown table and writes JSON (docs/quantization.md)::

    python -m edgeq.quant.variants MODEL.onnx --images 200 --heldout 300 \\
        --row sim,percentile,int8-sym --row synth,percentile,int8-sym --row sim,percentile,uint8,/conv/Conv

Speed: every row's file and the fp32 file through ONNX Runtime (and OpenVINO when installed),
interleaved, median ms per 16-rotation batch, with the load average (:mod:`edgeq.quant.speed`).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..data.policy_states import HELDOUT_OFFSET, policy_states
from ..fileio import atomic_write_text
from ..runtime.onnx_meta import read_spec
from .fidelity import Reference, Side
from .mixed import Workbench, speed_cost
from .ptq import CalibrationJob, CalibrationOptions, calibration_states

Row = Tuple[str, str, str, Tuple[str, ...]]  # data, method, activations, float nodes


def parse_row(text: str) -> Row:
    parts = text.split(",")
    return (parts[0], parts[1], parts[2], tuple(p for p in parts[3:] if p))


def sweep(model: Path, rows: Sequence[Row], images: int, heldout: int, seed: int = 0) -> Dict[str, Any]:
    """Fidelity (+ speed) of every row against fp32 on ``heldout`` held-out policy states."""
    spec, info = read_spec(model)
    held_states = policy_states(model, heldout, seed + HELDOUT_OFFSET, progress=True)
    held = (held_states, list(range(len(held_states))))
    fp32 = Side(model)
    reference = Reference(fp32, held[0], held[1], progress=True)
    out: List[Dict[str, Any]] = []
    files: Dict[str, Path] = {}
    with tempfile.TemporaryDirectory(prefix="edgeq-sweep-") as tmp:
        benches: Dict[Tuple[str, str, str], Workbench] = {}
        for data, method, act, float_nodes in rows:
            key = (data, method, act)
            opts = CalibrationOptions(
                images=images,
                method=method,
                activations=act,
                seed=seed,
                heldout=0,
                target="cpu" if act == "uint8" else "tensorrt",
            )
            t0 = time.perf_counter()
            if key not in benches:
                calib, _ = calibration_states(data, model, spec, opts, progress=True)
                d = Path(tmp) / f"b{len(benches)}"
                d.mkdir()
                job = CalibrationJob(model, spec, info, opts, calib, held, progress=True)
                benches[key] = Workbench(job, d, reference)
            bench = benches[key]
            variant, path = bench.evaluate(float_nodes)
            name = f"{data}-{method}-{act}" + (
                "-f" + "+".join(n.strip("/").split("/")[0] for n in float_nodes) if float_nodes else ""
            )
            files[name] = path
            out.append(
                {
                    "name": name,
                    "data": data,
                    "method": method,
                    "activations": act,
                    "float_nodes": list(float_nodes),
                    "seconds": time.perf_counter() - t0,
                    "report": variant.report.to_dict(),
                    "load_1min": os.getloadavg()[0],
                }
            )
        speed = speed_cost(model, files, spec)
    fp32.close()
    return {
        "model": str(model),
        "heldout": held_states.description,
        "images": images,
        "rows": out,
        "speed": speed,
    }


def markdown(result: Dict[str, Any]) -> str:
    """The sweep as a markdown table."""
    ms = result["speed"]["ms"]
    lines = [
        "| calibration data | method | activations | float layers | top-1 % (95% CI) | near % | same prim. "
        "% | regret mean % | p95 % | p99 % | max % | ORT ms | OpenVINO ms |",
        "|" + "---|" * 13,
    ]
    for r in result["rows"]:
        f = r["report"]
        ort_ms, ov_ms = _ms(ms, r["name"], "ort-int8"), _ms(ms, r["name"], "openvino")
        lines.append(
            f"| {r['data']} | {r['method']} | {r['activations']} | {','.join(r['float_nodes']) or 'none'} | "
            f"{100 * f['top1']:.1f} ({100 * f['top1_ci'][0]:.1f}-{100 * f['top1_ci'][1]:.1f}) | "
            f"{100 * f['near']:.1f} | {100 * f['same_primitive']:.1f} | {100 * f['regret_mean']:.2f} | "
            f"{100 * f['regret_p95']:.2f} | {100 * f['regret_p99']:.2f} | {100 * f['regret_max']:.2f} | "
            f"{ort_ms} | {ov_ms} |"
        )
    sp = result["speed"]
    lines.append(
        f"\nfp32: ORT {_ms(ms, 'fp32', 'ort-fp32')} ms, OpenVINO {_ms(ms, 'fp32', 'openvino')} ms; load "
        f"average during the speed runs {sp['load_1min']}"
        + (" (UNDER LOAD: ratios only)" if sp["under_load"] else "")
    )
    return "\n".join(lines)


def _ms(ms: Dict[str, float], name: str, backend: str) -> str:
    v = ms.get(f"{name} [{backend}]")
    return "-" if v is None else f"{v:.1f}"


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(prog="python -m edgeq.quant.variants", description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path)
    p.add_argument("--images", type=int, default=200)
    p.add_argument("--heldout", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--row",
        action="append",
        type=parse_row,
        required=True,
        help="data,method,activations[,float node...]",
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    result = sweep(args.model, args.row, args.images, args.heldout, args.seed)
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
    print(markdown(result))


if __name__ == "__main__":
    main()
