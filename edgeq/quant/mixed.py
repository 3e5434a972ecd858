"""Quantization driven by decisions: per-layer sensitivity and a mixed-precision search.

:func:`sensitivity` keeps one Conv layer in float at a time (all others INT8) and measures the
decision fidelity on held-out policy states; :func:`search` then keeps layers in float greedily,
most helpful first, until the gate (``min_top1`` / ``max_regret_p99``) is met or every trunk
layer is float, and reports what it costs in speed (ONNX Runtime, and OpenVINO when installed,
interleaved with the all-INT8 and fp32 files). Activation ranges are computed once and reused
by every variant (ORT's calibration cache), and the fp32 decisions are computed once, so each
variant costs one INT8 pass over the held-out states.

Written by hand over ORT's quantizer rather than NNCF: measured in docs/design.md §6.3, NNCF's
PTQ gave the same top-1 as ORT's percentile ranges on this network, and ``nodes_to_exclude``
is all the search needs. The output stays a QDQ ONNX (ORT, OpenVINO, TensorRT explicit).
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import onnx

from ..errors import EdgeqError
from .fidelity import FidelityReport, Reference, Side
from .ptq import (
    CalibrationJob,
    CalibrationOptions,
    CalibrationResult,
    HeldOutFit,
    calibration_info,
    calibration_states,
    cells_copy,
    cells_model,
    check_inputs,
    conv_nodes,
    fidelity_gate,
    head_nodes,
    measure_modes,
    preprocess_model,
    quantize_candidate,
    refine_info,
    refine_on,
    set_metadata,
    twin_copy,
    write_model,
)


@dataclass(frozen=True)
class Variant:
    """One mixed-precision file: which Conv nodes stay float, and how it decides."""

    float_nodes: Tuple[str, ...]
    report: FidelityReport

    def row(self) -> Dict[str, Any]:
        r = self.report
        return {
            "float_nodes": list(self.float_nodes),
            "top1": r.top1,
            "near": r.near,
            "regret_p99": r.regret_p99,
            "regret_max": r.regret_max,
        }


class Workbench:
    """Everything the variants share: the calibration ``job`` (with held-out states), the
    preprocessed model and ranges cache in ``workdir``, the fp32 reference decisions (``reference``,
    else computed on the job's held-out states)."""

    def __init__(self, job: CalibrationJob, workdir: Path, reference: Optional[Reference] = None) -> None:
        assert job.held is not None
        self.job, self.workdir = job, workdir
        self.model, self.spec, self.info, self.options = job.model, job.spec, job.info, job.options
        self.progress = job.progress
        self.pre = preprocess_model(job.model, workdir)
        self.cache = workdir / "ranges.json"
        proto = onnx.load(str(self.pre))
        heads = set(head_nodes(proto))
        self.layers = [n for n in conv_nodes(proto) if n not in heads]
        self.fp32: Optional[Side] = None
        if reference is None:
            self.fp32 = Side(job.model)
            reference = Reference(self.fp32, job.held[0], job.held[1], job.progress)
        self.reference = reference
        self.count = 0

    def build(self, float_nodes: Sequence[str]) -> Tuple[Path, onnx.ModelProto, Dict[str, Any]]:
        """Quantize with ``float_nodes`` kept float: (file with metadata, proto, info)."""
        self.count += 1
        out = self.workdir / f"variant-{self.count}.onnx"
        job = dataclasses.replace(self.job, options=_with(self.options, float_nodes=tuple(float_nodes)))
        excluded = quantize_candidate(job, self.pre, out, self.cache)
        proto = onnx.load(str(out))
        info = calibration_info(job, proto, excluded)
        set_metadata(proto, self.spec, info)
        onnx.save(proto, str(out))
        return out, proto, info

    def evaluate(self, float_nodes: Sequence[str]) -> Tuple[Variant, Path]:
        path, _, _ = self.build(float_nodes)
        side = Side(path)
        try:
            label = "all INT8" if not float_nodes else "float: " + ",".join(float_nodes)
            report = self.reference.against(side, label, side.backend_name, self.progress)
        finally:
            side.close()
        if self.progress:  # each variant's figures as they come: a long search can be read while it runs
            print(
                f"  {label}: top-1 {100 * report.top1:.1f}%, near {100 * report.near:.1f}%, "
                f"regret p99 {100 * report.regret_p99:.2f}%",
                file=sys.stderr,
                flush=True,
            )
        return Variant(tuple(float_nodes), report), path

    def close(self) -> None:
        if self.fp32 is not None:
            self.fp32.close()


def _with(options: CalibrationOptions, **changes: Any) -> CalibrationOptions:
    from dataclasses import replace

    return replace(options, **changes)


def meets(report: FidelityReport, options: CalibrationOptions) -> bool:
    gate = fidelity_gate(report, options)
    return gate is None or bool(gate["passed"])


def sensitivity(bench: Workbench) -> List[Variant]:
    """One trunk layer in float at a time (the rest INT8), in graph order."""
    return [bench.evaluate([layer])[0] for layer in bench.layers]


def score(v: Variant) -> Tuple[float, float]:
    return (v.report.top1, -v.report.regret_p99)


def greedy(
    bench: Workbench, base: Tuple[Variant, Path], single: List[Variant]
) -> Tuple[Variant, Path, List[Variant]]:
    """Add float layers, most helpful alone first, until the gate passes; returns the chosen one.

    Stops one layer short of all-float (that file would be the fp32 model, and ORT writes no
    QDQ node into it)."""
    order = [v.float_nodes[0] for v in sorted(single, key=score, reverse=True)]
    tried: List[Variant] = []
    chosen, path = base
    for k in range(1, len(order)):
        if meets(chosen.report, bench.options):
            break
        if k == 1:  # measured already by the sensitivity pass
            chosen = next(v for v in single if v.float_nodes == (order[0],))
            path = bench.build(chosen.float_nodes)[0]
        else:
            try:
                chosen, path = bench.evaluate(sorted(order[:k], key=bench.layers.index))
            except EdgeqError:  # ORT left too little to quantize (no QDQ node): nothing further to try
                break
        tried.append(chosen)
    return chosen, path, tried


def speed_cost(model: Path, files: Dict[str, Path], spec: Any) -> Dict[str, Any]:
    """ms per decision batch on ORT (and OpenVINO when installed), interleaved, with the load."""
    import importlib.util

    import numpy as np

    from .speed import interleaved_ms

    batch = (
        np.random.default_rng(0)
        .standard_normal((spec.num_rotations, 4, spec.input_size, spec.input_size))
        .astype(np.float32)
    )
    runs: List[Tuple[str, Path, str]] = [("fp32", model, "ort-fp32")] + [
        (k, p, "ort-int8") for k, p in files.items()
    ]
    if importlib.util.find_spec("openvino") is not None:
        runs += [("fp32", model, "openvino")] + [(k, p, "openvino") for k, p in files.items()]
    return interleaved_ms(runs, batch)


def search(
    model: Union[str, Path],
    data: Any,
    options: CalibrationOptions,
    output: Optional[Union[str, Path]] = None,
    progress: bool = False,
) -> CalibrationResult:
    """Mixed precision: the fewest float trunk layers that meet the gate; writes the chosen file."""
    t0 = time.perf_counter()
    model = Path(model)
    if not options.gated:
        raise EdgeqError(
            "mixed precision searches for a fidelity target; give min_top1 and/or max_regret_p99",
            params=("min_top1", "max_regret_p99"),
        )
    spec, info, output = check_inputs(model, output, options)
    calib, held = calibration_states(data, model, spec, options, progress)
    if held is None:
        raise EdgeqError("mixed precision needs held-out heightmaps; give heldout=N > 0", params=("heldout",))
    with tempfile.TemporaryDirectory(prefix="edgeq-mixed-") as tmp:
        bench = Workbench(CalibrationJob(model, spec, info, options, calib, held, progress), Path(tmp))
        try:
            base, base_path = bench.evaluate([])
            single = [] if meets(base.report, options) else sensitivity(bench)
            chosen, path, tried = (
                (base, base_path, []) if not single else greedy(bench, (base, base_path), single)
            )
        finally:
            bench.close()
        proto = onnx.load(str(path))
        job = dataclasses.replace(bench.job, options=_with(options, float_nodes=chosen.float_nodes))
        info = calibration_info(
            job, proto, sorted(set(head_nodes(onnx.load(str(bench.pre))) + list(chosen.float_nodes)))
        )
        info["mixed_precision"] = {
            "float_nodes": list(chosen.float_nodes),
            "all_int8": base.row(),
            "sensitivity": [v.row() for v in single],
            "tried": [v.row() for v in tried],
            "speed": speed_cost(model, {"all-int8": base_path, "chosen": path}, spec),
            "selected_on": "the held-out states of the report (selection and report share them)",
        }
        report = chosen.report
        info["fidelity"] = {k: getattr(report, k) for k in ("images", "top1", "near", "regret_p99", "source")}
        info["fidelity_gate"] = fidelity_gate(report, options)
        cells = None
        if refine_on(options):  # the chosen file names its float twin and cells rule, as calibrate's do
            cells, why = cells_model(model, spec, Path(tmp))
            # cells (path, geometry): the cells row runs the graph deployed
            reports, measured = measure_modes(job, path, str(output), cells=cells)
            meta = getattr(held[0], "meta", None)
            fit = HeldOutFit(measured, reports, meta if isinstance(meta, dict) else None)
            info["refine"] = refine_info(model, options, spec, fit, (cells, why))
            info["fidelity_refined"] = {m: r.summary() for m, r in reports.items() if m != "int8"}
            twin_copy(model, output)
            if cells is not None and "cells" in info["refine"]:
                cells_copy(cells[0], output)
    write_model(proto, spec, info, output)
    return CalibrationResult(
        output, spec, info, time.perf_counter() - t0, report, note=describe_search(info["mixed_precision"])
    )


def describe_search(mp: Dict[str, Any]) -> str:
    lines = ["mixed precision (one trunk layer float at a time, then greedy):"]
    for row in mp["sensitivity"]:
        lines.append(
            f"  float {','.join(row['float_nodes'])}: top-1 {100 * row['top1']:.1f}%, regret p99 "
            f"{100 * row['regret_p99']:.2f}%"
        )
    lines.append(f"  chosen float layers: {', '.join(mp['float_nodes']) or 'none'}")
    sp = mp["speed"]
    lines.append(
        "  speed (ms per decision batch, median, interleaved; load "
        + f"{sp['load_1min']}"
        + (", UNDER LOAD" if sp["under_load"] else "")
        + "): "
        + ", ".join(f"{k} {v:.1f}" for k, v in sp["ms"].items())
    )
    return "\n".join(lines)


def search_cli(
    model: Union[str, Path], data: Any, options: CalibrationOptions, output: Optional[Union[str, Path]] = None
) -> CalibrationResult:
    return search(model, data, options, output, progress=True)
