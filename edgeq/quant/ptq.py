"""INT8 post-training quantization of an exported model with ONNX Runtime (QDQ format).

:func:`calibrate` runs named steps: :func:`check_inputs`, :func:`calibration_states` (policy
states of the fp32 model in the simulator, a heightmap folder, or synthetic tabletops),
:func:`quantize_candidate` (ORT's ``quant_pre_process``, activation ranges fed through the same
:class:`~edgeq.runtime.preprocess.Preprocessor` inference uses, ``quantize_static``), the
decision-fidelity report on held-out heightmaps (:mod:`edgeq.quant.fidelity`, never the
calibration states), the optional gate (``min_top1`` / ``max_regret_p99``) and
:func:`write_model`. A file that misses the gate is still written, with ``fidelity_gate.passed``
false in its metadata, so a user can inspect it.

Targets (``target``): ``tensorrt`` = signed int8 activations with zero point 0, what TensorRT's
explicit quantization takes (the file also runs on ORT and OpenVINO); ``cpu`` = unsigned uint8
activations, measured faster and more faithful on ORT and OpenVINO on x86 (docs/quantization.md).
Defaults (docs/quantization.md): min-max ranges, 7-bit per-channel weights, the final 1x1
head kept in float. Calibration is fed in chunks of CHUNK heightmaps so memory stays flat.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import onnx
from onnxruntime.quantization.shape_inference import quant_pre_process

from ..data import HeightmapSource, calibration_source
from ..errors import EdgeqError, choice_error
from ..fileio import atomic_path, file_sha256, library_call, working_folder
from ..progress import progress_bar
from ..runtime.cpu import int8_class
from ..runtime.digest import seal
from ..runtime.onnx_meta import INPUT_NAME, metadata_props, read_spec
from ..runtime.refine.rule import DEFAULT_COVERAGE
from ..runtime.spec import ModelSpec
from ..version import __version__
from .ort_quant import (
    CHUNK,
    METHODS,
    HeightmapCalibrationReader,
    QdqJob,
    check_runs,
    compute_ranges,
    kept_ranges_ok,
    quantize_qdq,
)

__all__ = [
    "ACTIVATIONS",
    "CHUNK",
    "METHODS",
    "TARGETS",
    "CalibrationOptions",
    "CalibrationResult",
    "HeightmapCalibrationReader",
    "calibrate",
    "compute_ranges",
    "default_output",
    "head_nodes",
    "quantize_qdq",
]

ACTIVATIONS = ("int8-sym", "uint8")
TARGETS = {"tensorrt": "int8-sym", "cpu": "uint8"}  # target -> activation type
States = Tuple[HeightmapSource, List[int]]


@dataclass(frozen=True)
class CalibrationOptions:
    """What :func:`calibrate` does; the defaults are the measured best (docs/quantization.md)."""

    images: int = 1000  # heightmaps drawn for calibration (the paper: 1000)
    #: activation range method: minmax | entropy | percentile. Min-max keeps the largest
    #: activations, where the best Q lies; percentile (99.999 %) clips them and, on the shipped
    #: FCN, doubled the largest INT8 gaps at the decision (docs/quantization.md)
    method: str = "minmax"
    per_channel: bool = True  # one weight scale per output channel
    quantize_head: bool = False  # also quantize the final 1x1 conv(s) producing Q
    activations: Optional[str] = None  # int8-sym | uint8; None: what the target takes
    seed: int = 0  # seed of the random draw / of the calibration rollouts
    heldout: int = 200  # held-out heightmaps for the fidelity report and the refine bounds; 0 skips it
    target: str = "tensorrt"  # tensorrt (int8 symmetric activations) | cpu (uint8, ORT / OpenVINO on x86)
    min_top1: Optional[float] = None  # gate: fidelity top-1 must reach this fraction
    max_regret_p99: Optional[float] = None  # gate: regret p99 (share of the Q range) must stay below
    float_nodes: Tuple[str, ...] = field(default_factory=tuple)  # conv nodes kept in float (mixed precision)
    #: the float twin: "auto" (named in the file, adaptive re-scoring at run time with the bound
    #: measured on the held-out states), a number k (the file's default is to re-score the k best
    #: rotations) or "off" / 0 (plain INT8: no twin named). See edgeq.runtime.refine.
    refine: Union[str, int] = "auto"
    #: the adaptive rule's coverage: the float-best rotation of a new state is re-scored with at
    #: least this probability (split-conformal quantile of the held-out states' gaps and ranks)
    refine_coverage: float = DEFAULT_COVERAGE
    #: 7-bit weights [-64, 64] (ORT's reduce_range): no u8 x s8 pair sum can saturate int16 on CPUs
    #: without VNNI (AVX2, AVX-512BW), so the file computes the same numbers on every CPU class
    #: (edgeq.runtime.cpu; measured in docs/quantization.md). False: 8-bit weights [-127, 127].
    reduce_range: bool = True
    #: rotations of each calibration heightmap fed to the range calibrator (evenly spaced, the
    #: offset moving from one heightmap to the next; edgeq.quant.ort_quant.calibration_rotations):
    #: the 16 of one heightmap are strongly correlated: 2 gave the fidelity of 16 (within its
    #: interval; activation scales within 2 %) at an eighth of the cost (docs/quantization.md,
    #: "Time"); 16 (or more): all of them
    calib_rotations: int = 2
    #: a draft network of the model's geometry (``edgeq distill`` then ``edgeq export``, fp32 or
    #: INT8): :func:`calibrate` then writes the model's draft file instead of an INT8 file
    #: (:func:`calibrate_draft`)
    draft: Optional[str] = None

    @property
    def act_type(self) -> str:
        return self.activations or TARGETS.get(self.target, "int8-sym")

    def check(self) -> None:
        if self.method not in METHODS:
            raise choice_error("calibration method", self.method, METHODS)
        if self.target not in TARGETS:
            raise choice_error("target", self.target, TARGETS)
        if self.activations is not None and self.activations not in ACTIVATIONS:
            raise choice_error("activation type", self.activations, ACTIVATIONS)
        if self.target == "tensorrt" and self.act_type != "int8-sym":
            raise EdgeqError(
                f"activations={self.act_type} does not run on TensorRT (explicit INT8 takes int8-sym); "
                "use target=cpu",
                params=("activations", "target"),
            )
        if not isinstance(self.images, int) or self.images < 1:
            raise EdgeqError(f"images={self.images!r} must be a whole number >= 1", params=("images",))
        r = self.calib_rotations
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise EdgeqError(
                f"calibration rotations per heightmap {r!r} must be a whole number >= 1 (16: all of them)"
            )
        if self.heldout < 0:
            raise EdgeqError(f"heldout={self.heldout} must be >= 0", params=("heldout",))
        if self.min_top1 is not None and not 0.0 <= self.min_top1 <= 1.0:
            raise EdgeqError(
                f"min_top1={self.min_top1} must be a fraction in [0, 1] (e.g. 0.95)", params=("min_top1",)
            )
        if self.max_regret_p99 is not None and not 0.0 <= self.max_regret_p99 <= 1.0:
            raise EdgeqError(
                f"max_regret_p99={self.max_regret_p99} must be a fraction of the Q range "
                "in [0, 1] (e.g. 0.01)",
                params=("max_regret_p99",),
            )
        from ..runtime.refine import conformal_index, parse_request

        word = parse_request(self.refine).word  # k against the model's rotations: check_inputs

        cov = self.refine_coverage
        conformal_index(1, float(cov) if isinstance(cov, (int, float)) and not isinstance(cov, bool) else cov)
        if word in ("adaptive", "cells", "twin"):
            raise EdgeqError(
                f"refine={word} is not a calibration choice: auto writes both rules (cells where the "
                "network allows, and rotations); give auto, 0 (no float twin) or a number of rotations",
                params=("refine",),
            )
        if self.gated and self.heldout == 0:
            raise EdgeqError(
                "min_top1 / max_regret_p99 need held-out heightmaps; give heldout=N > 0",
                params=("min_top1", "max_regret_p99", "heldout"),
            )

    @property
    def gated(self) -> bool:
        return self.min_top1 is not None or self.max_regret_p99 is not None


@dataclass
class CalibrationResult:
    path: Path
    spec: ModelSpec
    info: Dict[str, Any]
    seconds: float
    fidelity: Optional[Any] = None  # edgeq.quant.fidelity.FidelityReport (of the file's default mode)
    note: str = ""
    modes: Dict[str, Any] = field(default_factory=dict)  # mode -> FidelityReport (plain and refined)

    @property
    def gate(self) -> Optional[Dict[str, Any]]:
        return self.info.get("fidelity_gate")

    @property
    def failed(self) -> bool:
        return self.gate is not None and not self.gate["passed"]

    def describe(self) -> str:
        size = f"{self.path.stat().st_size / 1e6:.1f} MB, {self.seconds:.1f} s"
        d, c = self.info.get("draft"), self.info.get("calibration")
        if d is not None:
            lines = [
                f"wrote {self.path} (draft of {d['policy']}: {self.spec.arch}, "
                f"{self.info.get('precision', 'fp32')}, {size}, made from {d['made_from']})"
            ]
        else:
            lines = [
                f"wrote {self.path} (int8-qdq, target {c['target']}, {size})",
                f"calibration: {c['images']} heightmaps from {c['data']}, seed {c['seed']}, method "
                f"{c['method']}, per-channel {'on' if c['per_channel'] else 'off'}, activations "
                f"{c['activations']}, weights {c.get('weights', 'int8-sym')}, calibrated on int8 class "
                f"{c.get('int8_class', '?')}, float nodes {c['excluded_nodes'] or 'none'}",
                f"QDQ: {c['quantize_nodes']} QuantizeLinear, {c['dequantize_nodes']} DequantizeLinear",
            ]
        if self.info.get("refine") is not None:
            from ..runtime.refine import RefineRecord

            r = RefineRecord.from_dict(self.info["refine"], f"'{self.path.name}'", self.spec.num_rotations)
            who = "draft" if r.draft else "INT8"
            c = r.cells
            if r.default_word == "cells" and c is not None:
                scenes = f" from {c.scenes} scenes" if c.scenes else ""
                how = (
                    f"the cells under pixels within {c.bound:.4g} Q of the {who} best, in the {c.cap} "
                    f"best rotations (pixel gap of the fp32 decision on {c.states} held-out "
                    f"states{scenes}, conformal at {100 * (c.coverage or 0):.1f} %; cells graph {c.model})"
                )
            elif r.default_word == "adaptive":
                how = (
                    f"the rotations within {r.bound:.4g} of the {who} best, at most {r.max_rotations} "
                    f"(on {r.bound_states} held-out states, conformal at {100 * (r.coverage or 0):.1f} %)"
                )
            else:
                how = f"the {r.default_k} best rotations"
            lines.append(
                f"float twin: {r.float_model} beside it; at run time it re-scores {how} "
                f"(--refine 0: {'the draft alone' if r.draft else 'plain INT8'})"
            )
            if r.cells_refused:
                lines.append(f"cells rule: none ({r.cells_refused})")
        if self.modes:
            from .fidelity import modes_lines

            lines += modes_lines([r.summary() for r in self.modes.values()])
        if self.fidelity is not None:
            lines.append(self.fidelity.describe())
        if self.gate is not None:
            lines.append(gate_text(self.gate))
        if self.note:
            lines.append(self.note)
        return "\n".join(lines)


def gate_text(gate: Dict[str, Any]) -> str:
    verdict = "passed" if gate["passed"] else "FAILED (file kept, marked failed in its metadata)"
    return f"fidelity gate {verdict}: " + "; ".join(gate["checks"])


def default_output(model: Union[str, Path]) -> Path:
    """``<model stem>.int8.onnx`` beside the input."""
    model = Path(model)
    return model.with_name(model.stem + ".int8.onnx")


def resolve_source(
    data: Union[None, str, Path, HeightmapSource], spec: ModelSpec, count: int, seed: int
) -> HeightmapSource:
    """The given source, a policy-state ``.npz``, a folder's source (a VPG log: its executed states),
    or (None / ``synth``) ``count`` synthetic tabletops of ``seed``: :func:`edgeq.data.calibration_source`."""
    return calibration_source(data, spec, count, seed)


def head_nodes(proto: onnx.ModelProto) -> List[str]:
    """Names of the nodes computing Q: the convs that feed the graph output (through Concat etc.)."""
    producer = {o: n for n in proto.graph.node for o in n.output}
    heads: List[str] = []
    todo = [o.name for o in proto.graph.output]
    while todo:
        node = producer.get(todo.pop())
        if node is None:
            continue
        if node.op_type in ("Conv", "Gemm", "MatMul", "ConvTranspose"):
            heads.append(node.name)
        elif node.op_type in (
            "Concat",
            "Identity",
            "Reshape",
            "Transpose",
            "Squeeze",
            "Unsqueeze",
            "Flatten",
        ):
            todo.extend(i for i in node.input if i in producer)
    return sorted(heads)


def conv_nodes(proto: onnx.ModelProto) -> List[str]:
    """Names of the Conv nodes in graph order (the layers mixed precision chooses among)."""
    return [n.name for n in proto.graph.node if n.op_type == "Conv"]


def validate_items(source: HeightmapSource, indices: Sequence[int], spec: ModelSpec, progress: bool) -> None:
    """Read every chosen heightmap once, so a bad file fails before minutes of calibration: the
    checks ``Runtime.step`` makes (size, dtype, depth in metres),
    :func:`edgeq.data.checks.check_heightmaps`."""
    from ..data.checks import check_heightmaps

    check_heightmaps(source, indices, spec, progress)


def check_inputs(
    model: Path, output: Optional[Union[str, Path]], options: CalibrationOptions
) -> Tuple[ModelSpec, Dict[str, Any], Path]:
    """Step 1: valid options, an fp32 edgeq ONNX input, an output that is not the input."""
    options.check()
    spec, info = read_spec(model)
    if info.get("precision", "fp32") != "fp32":
        raise EdgeqError(f"'{model}' is already {info.get('precision')}; calibrate the fp32 export")
    out = Path(output) if output is not None else default_output(model)
    if out.suffix != ".onnx":
        raise EdgeqError(f"output '{out}' must end in .onnx")
    if out.resolve() == model.resolve():
        raise EdgeqError(f"output '{out}' would overwrite the input model; choose another path")
    from ..runtime.refine import parse_request

    parse_request(options.refine, spec.num_rotations)
    if refine_on(options):
        twin_copy(model, out, check_only=True)
    return spec, info, out


def refine_on(options: CalibrationOptions) -> bool:
    """Whether the INT8 file names its float twin (every --refine but 0 / off)."""
    from ..runtime.refine import parse_request

    return parse_request(options.refine).word != "off"


def twin_copy(model: Path, output: Path, check_only: bool = False) -> Optional[Path]:
    """The float twin lives beside the INT8 file under the fp32 file's name: nothing to do when the
    output is beside the input; else a copy (``check_only``: only check it can be made). A different
    file of that name there is refused, never overwritten; ONNX files with external weights are
    not copied (write the INT8 file beside them)."""
    dest = output.parent / model.name
    if dest.resolve() == model.resolve():
        return None
    if dest.exists():
        if dest.is_file() and file_sha256(dest) == file_sha256(model):
            return None
        raise EdgeqError(
            f"'{dest}' exists and is not '{model}'; the INT8 file's float twin goes there under that name: "
            "choose another output folder, or refine=0 for no twin",
            params=("refine",),
        )
    proto = onnx.load(str(model), load_external_data=False)
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in proto.graph.initializer):
        raise EdgeqError(
            f"'{model}' keeps its weights in external files; write the INT8 file beside it "
            "(its float twin) or give refine=0",
            params=("refine",),
        )
    if check_only:
        return None
    with atomic_path(dest) as tmp:
        tmp.write_bytes(model.read_bytes())
    return dest


@dataclass(frozen=True)
class HeldOutFit:
    """What the held-out states measured for the refine rules: per state ``measured`` (``gap``,
    ``rank``, ``pixel_gap``: :meth:`edgeq.quant.fidelity.Reference.modes`), the fidelity ``reports``
    by mode, and the source's ``meta`` (its number of ``scenes``)."""

    measured: Optional[List[Dict[str, Any]]] = None
    reports: Optional[Dict[str, Any]] = None
    meta: Optional[Dict[str, Any]] = None


def refine_info(
    model: Path,
    options: CalibrationOptions,
    spec: ModelSpec,
    fit: HeldOutFit,
    cells: Tuple[Optional[Tuple[Path, Any]], str] = (None, ""),
    proposer: str = "int8",
) -> Dict[str, Any]:
    """The ``refine`` record of an INT8 file (:class:`edgeq.runtime.refine.RefineRecord`): its float
    twin (name, sha256); the cells rule (its cells graph, the pixel bound and rotation cap fitted
    on the held-out policy states at ``--refine-coverage``, their number and scenes) where the
    network's receptive field is local, else why not (``cells``: :func:`cells_model`'s answer);
    the whole-rotation rule; the file's default mode."""
    from ..runtime.refine import (
        CellsRecord,
        Mode,
        RefineRecord,
        bound_from_gaps,
        cap_from_ranks,
        cells_rule,
        parse_request,
    )
    from ..runtime.refine.rule import CELLS_BOUND_MARGIN

    request = parse_request(options.refine, spec.num_rotations)
    K, cov, measured = spec.num_rotations, float(options.refine_coverage), fit.measured
    made, why = cells
    fields: Dict[str, Any] = {"max_rotations": K}
    cells_rec = None
    if measured:
        g = np.asarray([m["gap"] for m in measured], dtype=np.float64)
        ranks = [m["rank"] for m in measured]
        fields.update(
            bound=bound_from_gaps(g, cov),
            max_rotations=cap_from_ranks(ranks, K, cov),
            coverage=cov,
            bound_states=int(g.size),
            gap_max=float(g.max()),
            rank_max=int(max(ranks)),
            gap_p50=float(np.percentile(g, 50)),
            gap_p95=float(np.percentile(g, 95)),
        )
        if made is not None:
            pg = np.asarray([m["pixel_gap"] for m in measured], dtype=np.float64)
            cells_bound, cells_cap = cells_rule(pg, ranks, K, cov)
            scenes = (fit.meta or {}).get("scenes")
            rep = (fit.reports or {}).get(Mode("cells", 0, 0.0, 1, proposer).label)
            cells_rec = CellsRecord(
                model=made[0].name,
                sha256=file_sha256(made[0]),
                block=int(made[1].block),
                bound=cells_bound,
                cap=cells_cap,
                quantile=bound_from_gaps(pg, cov),
                margin=CELLS_BOUND_MARGIN,
                coverage=cov,
                states=int(pg.size),
                scenes=scenes
                if isinstance(scenes, int) and not isinstance(scenes, bool) and scenes >= 1
                else None,
                pixel_gap_p50=float(np.percentile(pg, 50)),
                pixel_gap_p95=float(np.percentile(pg, 95)),
                pixel_gap_max=float(pg.max()),
                float_work_mean=float(rep.float_work_mean) if rep is not None else None,
                windows_mean=_blocks_mean(rep.float_work_mean, made[1], cells_cap)
                if rep is not None
                else None,
            )
    if request.word == "fixed" or not measured:
        default, default_k = "fixed", request.k or min(4, K)
    else:
        default, default_k = ("cells" if cells_rec is not None else "adaptive"), min(4, K)
    record = RefineRecord(
        float_model=model.name,
        float_sha256=file_sha256(model),
        default=default,
        default_k=default_k,
        cells=cells_rec,
        cells_refused=why[:300] if made is None and why else None,
        proposer=None if proposer == "int8" else proposer,
        **fields,
    )
    return record.to_dict()


def _blocks_mean(float_work: float, geometry: Any, cap: int) -> float:
    """The float work of a step in cell blocks (what the path choice times a step with), at most what
    the plan can send in one step: a rotation that would take more blocks is re-scored whole."""
    from ..runtime.trt.cells_engine import blocks_per_rotation

    per_block = max(float(geometry.block_cost), 1e-9)
    return float(min(float_work / per_block, cap * blocks_per_rotation(geometry)))


def default_mode(info: Dict[str, Any], output: Path, spec: ModelSpec) -> Any:
    """The mode the INT8 file's record gives ``refine=auto`` (:func:`edgeq.runtime.refine.resolve`)."""
    from ..runtime.refine import Request, file_request

    return file_request(info, output.name, Request("auto"), spec.num_rotations)[0]


def cells_model(model: Path, spec: ModelSpec, workdir: Path) -> Tuple[Optional[Tuple[Path, Any]], str]:
    """The twin's cells graph in ``workdir`` and its geometry; (None, why) when the network's
    receptive field cannot be derived (whole-rotation re-scoring only)."""
    from .cells_graph import write_cells_model

    path = workdir / f"{model.stem}.cells.onnx"
    try:
        geo = write_cells_model(model, path, spec.input_size, file_sha256(model))
    except EdgeqError as e:
        return None, str(e)
    return (path, geo), ""


def cells_copy(made: Path, output: Path) -> Path:
    """Put the cells graph beside the INT8 file (same content there already: nothing to do; an
    older cells graph of that name: replaced; any other file: refused, never overwritten)."""
    dest = output.parent / made.name
    if dest.exists():
        if dest.is_file() and file_sha256(dest) == file_sha256(made):
            return dest
        from ..runtime.onnx_meta import read_metadata_map

        try:
            kind = json.loads(read_metadata_map(dest).get("edgeq.info", "{}")).get("kind")
        except (EdgeqError, ValueError):
            kind = None
        if kind != "cells":
            raise EdgeqError(
                f"'{dest}' exists and is not an edgeq cells graph; the INT8 file's cells graph goes there "
                "under that name: choose another output folder, or refine=0",
                params=("refine",),
            )
    with atomic_path(dest) as tmp:
        tmp.write_bytes(made.read_bytes())
    return dest


def calibration_states(
    data: Any, model: Path, spec: ModelSpec, options: CalibrationOptions, progress: bool
) -> Tuple[States, Optional[States]]:
    """Step 2: (calibration, held-out) heightmaps. ``sim``: policy states of the fp32 model from
    disjoint scene sets (:func:`edgeq.data.policy_states.scene_states`); a folder or synthetic
    set: a seeded random split of one source."""
    if isinstance(data, (str, Path)) and str(data) == "sim":
        from ..data.policy_states import HELDOUT_OFFSET, HELDOUT_PER_SCENE, scene_states

        if options.images < 1:  # options.check() refuses it; kept for callers that skip it
            raise EdgeqError(f"images={options.images} must be >= 1", params=("images",))
        # calibration: whole episodes of independent scenes; held-out (the refine bound's states):
        # at most HELDOUT_PER_SCENE per scene, with the fp32 outputs the rollout computed (the reference)
        calib = scene_states(model, options.images, options.seed, None, progress=progress)
        held = (
            scene_states(
                model,
                options.heldout,
                options.seed + HELDOUT_OFFSET,
                HELDOUT_PER_SCENE,
                progress=progress,
                keep_outputs=True,
            )
            if options.heldout > 0
            else None
        )
        if held is not None and refine_on(options):  # every table of these states says so
            held.description += (
                "; the file's refine bound is fitted on these states (its adaptive rows: "
                "each half judged with the bound of the other half)"
            )
        held_states = (held, list(range(len(held)))) if held is not None else None
        return (calib, list(range(len(calib)))), held_states
    source = resolve_source(data, spec, options.images + options.heldout, options.seed)
    calib_idx, held_idx = source.split(options.images, options.heldout, options.seed)
    validate_items(source, calib_idx + held_idx, spec, progress)
    if held_idx and refine_on(options):  # a view of its own, so that its tables say what they are
        from ..data.source import Subset

        sub = Subset(source, held_idx)
        sub.description = (
            f"{source.description}, {len(held_idx)} held out (seed {options.seed + 1}); the file's refine "
            "bound is fitted on these states (its adaptive rows: each half judged with the bound of "
            "the other half)"
        )
        return (source, calib_idx), (sub, list(range(len(held_idx))))
    return (source, calib_idx), ((source, held_idx) if held_idx else None)


def preprocess_model(model: Path, workdir: Path) -> Path:
    """ORT's ``quant_pre_process`` (shape inference, graph optimisation) into ``workdir``."""
    pre = workdir / "pre.onnx"
    src = str(Path(model).resolve())
    with contextlib.redirect_stdout(io.StringIO()), working_folder(workdir):  # ORT may drop files in the cwd
        library_call("ONNX Runtime's shape inference", quant_pre_process, src, str(pre))
    return pre


@dataclass(frozen=True)
class CalibrationJob:
    """What every step of one calibration shares: the fp32 ``model``, its ``spec`` and
    ``edgeq.info``, the options, the calibration and held-out states, and whether to show progress."""

    model: Path
    spec: ModelSpec
    info: Dict[str, Any]
    options: CalibrationOptions
    calib: States
    held: Optional[States] = None
    progress: bool = False


def quantize_candidate(job: CalibrationJob, pre: Path, out: Path, cache: Optional[Path] = None) -> List[str]:
    """Step 3: activation ranges (or those in ``cache``) and ``quantize_static`` of the preprocessed
    model ``pre`` -> ``out``; returns the float nodes."""
    spec, options, calib, progress = job.spec, job.options, job.calib, job.progress
    input_name = job.info.get("input_name", INPUT_NAME)
    proto = onnx.load(str(pre))
    excluded = ([] if options.quantize_head else head_nodes(proto)) + list(options.float_nodes)
    cache = cache or out.with_name(out.stem + ".ranges.json")
    source, indices = calib
    rotations = min(int(getattr(options, "calib_rotations", spec.num_rotations)), spec.num_rotations)
    if not batch_is_dynamic(proto, input_name):  # a fixed batch of K takes every rotation of one heightmap
        rotations = spec.num_rotations
    label = f"calibrating ({options.method}, {rotations} of {spec.num_rotations} rotations per heightmap)"
    keep = kept_ranges(cache, source)
    from ..progress import note

    if not cache.exists() and keep is not None and kept_ranges_ok(keep, pre):  # an earlier run's, validated
        with atomic_path(cache) as tmp:
            tmp.write_bytes(keep.read_bytes())
        if progress:
            note(f"{label}: activation ranges of these {len(indices)} states from {keep}, not computed again")
    with progress_bar(label, len(indices), progress and not cache.exists()) as advance:
        reader = HeightmapCalibrationReader(source, indices, spec, input_name, advance, rotations=rotations)
        quantize_qdq(QdqJob(pre, out, options, tuple(sorted(set(excluded))), cache, keep), reader)
    return sorted(set(excluded))


def kept_ranges(cache: Path, source: Any) -> Optional[Path]:
    """Where the activation ranges of policy states are kept for later runs (the resume file beside
    the output goes once the output is written): ``policy-states/ranges-<key>.json`` beside the
    output, the key of :func:`edgeq.ranges_cache.ranges_key`. Only for scene-sampled policy states,
    whose description and indices name their content; None for any other data."""
    meta = getattr(source, "meta", None)
    key = cache.name.split(".calib-")[-1].split(".")[0] if ".calib-" in cache.name else ""
    if not isinstance(meta, dict) or meta.get("sampling") != "scenes" or len(key) != 16:
        return None
    return cache.parent / "policy-states" / f"ranges-{key}.json"


def batch_is_dynamic(proto: onnx.ModelProto, input_name: str) -> bool:
    """Whether the model's input batch dimension is free (packed calibration batches need it)."""
    for inp in proto.graph.input:
        if inp.name == input_name:
            dims = inp.type.tensor_type.shape.dim
            return bool(dims) and not dims[0].HasField("dim_value")
    return False


def calibration_info(job: CalibrationJob, proto: onnx.ModelProto, excluded: List[str]) -> Dict[str, Any]:
    """Step 4: the edgeq.info of the INT8 file ``proto`` (the fp32 file's plus how it was calibrated)."""
    model, info, calib, held, options = job.model, job.info, job.calib, job.held, job.options
    ops = [n.op_type for n in proto.graph.node]
    n_q, n_dq = ops.count("QuantizeLinear"), ops.count("DequantizeLinear")
    if n_q == 0 or n_dq == 0:
        raise EdgeqError(f"ONNX Runtime inserted no QuantizeLinear/DequantizeLinear nodes into '{model}'")
    new_info = dict(info)
    new_info.update(precision="int8-qdq", edgeq_version=__version__, target=options.target)
    new_info["calibration"] = {
        "method": options.method,
        "images": len(calib[1]),
        "seed": options.seed,
        "per_channel": options.per_channel,
        "activations": options.act_type,
        "target": options.target,
        "rotations_per_image": (
            min(int(options.calib_rotations), spec_rotations(info))
            if batch_is_dynamic(proto, info.get("input_name", INPUT_NAME))
            else spec_rotations(info)
        ),
        "weights": "int7-sym [-64, 64]" if options.reduce_range else "int8-sym",
        "reduce_range": options.reduce_range,
        "int8_class": int8_class(),
        "data": calib[0].description,
        "excluded_nodes": excluded,
        "heldout": len(held[1]) if held else 0,
        "heldout_data": held[0].description if held else None,
        "heldout_states": state_set(held[0], held[1]) if held else None,
        "quantize_nodes": n_q,
        "dequantize_nodes": n_dq,
        "onnxruntime": _ort_version(),
        "fp32_sha256": file_sha256(model),
    }
    return new_info


def spec_rotations(info: Dict[str, Any]) -> int:
    """The rotations of the model the ``edgeq.info`` belongs to (16 unless it says otherwise)."""
    k = info.get("num_rotations", 16)
    return int(k) if isinstance(k, int) and not isinstance(k, bool) and k >= 1 else 16


def state_set(source: Any, indices: Sequence[int]) -> Dict[str, Any]:
    """:func:`edgeq.quant.reference_cache.state_set`: the held-out states the bound is fitted on."""
    from .reference_cache import state_set as _state_set

    return _state_set(source, indices)


def set_metadata(proto: onnx.ModelProto, spec: ModelSpec, info: Dict[str, Any]) -> None:
    """The file's edgeq metadata, then its weight digest (``seal``: verified at every load)."""
    del proto.metadata_props[:]
    for key, value in metadata_props(spec, info).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    seal(proto)


def fidelity_gate(report: Any, options: CalibrationOptions) -> Optional[Dict[str, Any]]:
    """Step 5: the gate's verdict on the fidelity report (None when no gate was asked)."""
    if not options.gated:
        return None
    checks, passed = [], True
    if options.min_top1 is not None:
        ok = report.top1 >= options.min_top1
        passed &= ok
        checks.append(f"top-1 {100 * report.top1:.1f}% {'>=' if ok else '<'} {100 * options.min_top1:.1f}%")
    if options.max_regret_p99 is not None:
        ok = report.regret_p99 <= options.max_regret_p99
        passed &= ok
        checks.append(
            f"regret p99 {100 * report.regret_p99:.2f}% {'<=' if ok else '>'} "
            f"{100 * options.max_regret_p99:.2f}%"
        )
    return {
        "passed": bool(passed),
        "min_top1": options.min_top1,
        "max_regret_p99": options.max_regret_p99,
        "top1": report.top1,
        "regret_p99": report.regret_p99,
        "images": report.images,
        "checks": checks,
    }


def measure_modes(
    job: CalibrationJob, candidate: Path, label: str, cells: Any = None, proposer: str = "int8"
) -> Tuple[Dict[str, Any], List[Dict[str, Any]]]:
    """Fidelity of ``candidate`` against the job's fp32 model on its held-out states in every refine
    mode (:meth:`edgeq.quant.fidelity.Reference.modes`, rules cross-fitted at the job's coverage),
    and what each state measures for the bounds; ``cells``: the cells graph made for it."""
    from .fidelity import ModesPlan, Reference, Side

    assert job.held is not None
    held, progress = job.held, job.progress
    a, b = Side(job.model), Side(candidate)
    try:
        ref = Reference(a, held[0], held[1], progress)
        plan = ModesPlan(coverage=job.options.refine_coverage, cells=cells, proposer=proposer)
        return ref.modes(b, label, b.backend_name, plan, progress)
    finally:
        a.close()
        b.close()


def write_model(proto: onnx.ModelProto, spec: ModelSpec, info: Dict[str, Any], output: Path) -> None:
    """Step 6: metadata in, saved atomically beside the target, checked to load and run."""
    set_metadata(proto, spec, info)
    with atomic_path(output) as tmp:
        onnx.save(proto, str(tmp))
        check_runs(tmp, spec, info.get("input_name", INPUT_NAME))


@dataclass(frozen=True)
class Candidate:
    """The file the held-out states judge and the refine record is written for: its graph
    ``proto`` and ``spec``, what it is to the fp32 model (``proposer``: its INT8 copy, or a draft)
    and the working folder of the run."""

    proto: onnx.ModelProto
    spec: ModelSpec
    workdir: Path
    proposer: str = "int8"


def fit_candidate(
    job: CalibrationJob, cand: Candidate, new_info: Dict[str, Any], output: Path
) -> Tuple[Optional[Any], Dict[str, Any]]:
    """Steps 5-6 of either kind of file: its fidelity on the held-out states in every refine mode,
    the refine record fitted on them (into ``new_info``), the gate, and the float twin and cells
    graph put beside ``output``. Returns (the report of the file's default mode, every mode's)."""
    model, spec, options, held = job.model, job.spec, job.options, job.held
    report, reports, gaps = None, {}, None
    cells, cells_why = (None, "")
    if refine_on(options):
        cells, cells_why = cells_model(model, spec, cand.workdir)
    from ..runtime.refine import Mode

    plain = Mode("plain", proposer=cand.proposer).label
    if held is not None:
        path = cand.workdir / "candidate.onnx"
        set_metadata(cand.proto, cand.spec, new_info)
        onnx.save(cand.proto, str(path))
        # cells (path, geometry): the cells row runs the graph deployed
        reports, gaps = measure_modes(job, path, str(output), cells=cells, proposer=cand.proposer)
        report = reports[plain]
        new_info["fidelity"] = report.summary()
    if refine_on(options):
        meta = getattr(held[0], "meta", None) if held is not None else None
        fit = HeldOutFit(gaps, reports, meta if isinstance(meta, dict) else None)
        new_info["refine"] = refine_info(model, options, spec, fit, (cells, cells_why), cand.proposer)
        if reports:
            new_info["fidelity_refined"] = {m: r.summary() for m, r in reports.items() if m != plain}
            report = reports.get(default_mode(new_info, output, cand.spec).label, report)
    if report is not None:
        gate = fidelity_gate(report, options)
        if gate is not None:
            gate["mode"] = report.mode
            new_info["fidelity_gate"] = gate
    if refine_on(options):
        twin_copy(model, output)
        if cells is not None and "cells" in new_info["refine"]:
            cells_copy(cells[0], output)
    return report, reports


def default_draft_output(model: Union[str, Path]) -> Path:
    """``<policy stem>.draft.onnx`` beside the policy: where ``Runtime(policy, refine="draft")``
    looks for it."""
    from ..runtime.refine.twin import draft_name

    model = Path(model)
    return model.with_name(draft_name(model.name))


#: what a draft file's edgeq.info keeps of the file it was made from (the rest is this run's)
DRAFT_DROPPED = ("refine", "fidelity", "fidelity_refined", "fidelity_gate", "draft")


def calibrate_draft(
    model: Union[str, Path],
    data: Union[None, str, Path, HeightmapSource] = "sim",
    options: CalibrationOptions = CalibrationOptions(),
    output: Optional[Union[str, Path]] = None,
    progress: bool = False,
) -> CalibrationResult:
    """The draft file of the fp32 policy ``model``: the network ``options.draft`` (an edgeq ONNX
    file of the policy's geometry, fp32 or INT8: ``edgeq distill``, ``edgeq export``, ``edgeq calibrate``)
    with a refine record that names the policy as its float twin and the rules fitted, as for an
    INT8 file, on the policy's held-out states (the draft's Q maps against the policy's fp32 Q);
    written to ``output`` (default :func:`default_draft_output`), the twin and cells graph beside
    it (docs/design.md §6.7)."""
    from ..runtime.refine.twin import check_kind, same_spec

    t0 = time.perf_counter()
    model, draft = Path(model), Path(str(options.draft))
    spec, info, output = check_inputs(
        model, output if output is not None else default_draft_output(model), options
    )
    if not refine_on(options):
        raise EdgeqError(
            f"refine={options.refine!r}: a draft proposes for its policy's float cells; give auto",
            params=("refine",),
        )
    if options.heldout < 1:
        raise EdgeqError(
            "a draft's bound is fitted on held-out policy states; give heldout=N >= 1", params=("heldout",)
        )
    dspec, dinfo = read_spec(draft)
    if output.resolve() == draft.resolve():
        raise EdgeqError(f"output '{output}' would overwrite the draft '{draft}'; choose another path")
    if file_sha256(draft) == file_sha256(model):
        raise EdgeqError(
            f"draft '{draft}' is the policy '{model}' itself; give a cheaper network (edgeq distill)",
            params=("draft",),
        )
    same_spec(dspec, spec, draft.name, model.name, draft=True)
    check_kind(draft, dinfo, draft.name)
    calib, held = calibration_states(data, model, spec, options, progress)
    if held is None:
        raise EdgeqError("a draft's bound needs held-out states; the data gave none", params=("heldout",))
    new_info = {k: v for k, v in dinfo.items() if k not in DRAFT_DROPPED}
    new_info["draft"] = {
        "policy": model.name,
        "policy_sha256": file_sha256(model),
        "made_from": draft.name,
        "made_from_sha256": file_sha256(draft),
        "heldout": len(held[1]),
        "heldout_data": held[0].description,
        "heldout_states": state_set(held[0], held[1]),
        "edgeq_version": __version__,
    }
    job = CalibrationJob(model, spec, info, options, calib, held, progress)
    with tempfile.TemporaryDirectory(prefix="edgeq-draft-") as tmpdir:
        proto = onnx.load(str(draft))
        cand = Candidate(proto, dspec, Path(tmpdir), "draft")
        report, reports = fit_candidate(job, cand, new_info, output)
    write_model(proto, dspec, new_info, output)
    result = CalibrationResult(output, dspec, new_info, time.perf_counter() - t0, report)
    result.modes = reports
    return result


def calibrate(
    model: Union[str, Path],
    data: Union[None, str, Path, HeightmapSource] = "sim",
    options: CalibrationOptions = CalibrationOptions(),
    output: Optional[Union[str, Path]] = None,
    progress: bool = False,
) -> CalibrationResult:
    """Quantize the fp32 edgeq ONNX ``model`` to INT8 QDQ; see the module docstring. With
    ``options.draft``: the model's draft file instead (:func:`calibrate_draft`)."""
    if options.draft is not None:
        return calibrate_draft(model, data, options, output, progress)
    t0 = time.perf_counter()
    model = Path(model)
    spec, info, output = check_inputs(model, output, options)
    calib, held = calibration_states(data, model, spec, options, progress)
    with tempfile.TemporaryDirectory(prefix="edgeq-calib-") as tmpdir:
        pre = preprocess_model(model, Path(tmpdir))
        qdq = Path(tmpdir) / "candidate.onnx"
        # ranges kept beside the output: a rerun resumes
        from ..ranges_cache import forget_ranges, ranges_cache

        job = CalibrationJob(model, spec, info, options, calib, held, progress)
        excluded = quantize_candidate(job, pre, qdq, cache=ranges_cache(model, output, calib, options))
        proto = onnx.load(str(qdq))
        new_info = calibration_info(job, proto, excluded)
        report, reports = fit_candidate(job, Candidate(proto, spec, Path(tmpdir)), new_info, output)
    write_model(proto, spec, new_info, output)
    forget_ranges(output)
    result = CalibrationResult(output, spec, new_info, time.perf_counter() - t0, report)
    result.modes = reports
    if held is None and options.heldout:
        result.note = (
            f"fidelity skipped: all {len(calib[0])} heightmaps of {calib[0].description} went "
            "into calibration"
        )
    return result


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def result_dict(result: CalibrationResult) -> Dict[str, Any]:
    d: Dict[str, Any] = {"path": str(result.path), "seconds": result.seconds, "info": result.info}
    if result.fidelity is not None:
        d["fidelity"] = asdict(result.fidelity)
    if result.modes:
        d["modes"] = {m: asdict(r) for m, r in result.modes.items()}
    return json.loads(json.dumps(d))
