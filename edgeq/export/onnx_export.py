"""Checkpoint -> ONNX: eval mode, BatchNorm folded, dynamic batch axis, spec in the metadata.

Steps of :func:`export_onnx` (each one can fail with a one-line error, and then nothing is
written, the previous file at the destination stays as it was):

1. build the model from the checkpoint (eval mode) and fold every BatchNorm (:mod:`.fold`);
2. export with fixed names ``heightmaps`` -> ``q`` and a dynamic batch axis (the K rotations);
3. store the :class:`~edgeq.runtime.spec.ModelSpec` and info (precision, names, MACs, edgeq version,
   checkpoint SHA-256, arch) as ``metadata_props``; check no BatchNormalization node remains;
4. ``onnx.checker.check_model(full_check=True)``;
5. parity: ONNX Runtime vs the unfolded torch model on the rotations of synthetic tabletop
   heightmaps made by :class:`~edgeq.runtime.preprocess.Preprocessor` (what inference feeds), at two
   batch sizes. Max abs error must be <= ``tolerance`` x the range of torch's output.

Exporter: torch 2.13 defaults to the dynamo exporter; edgeq uses the TorchScript exporter
(``dynamo=False``) by default. On these models both give the same Conv/Relu graph after folding
and both pass the checker and parity, but the TorchScript one emits opset 17 natively (TensorRT
8.5, the last on the Jetson Xavier NX, reads opset <= 17; dynamo implements >= 18 and converts
down) and is 10x faster (0.5 s vs 6 s for fcn-160-4l, 18 s vs 94 s for vpg). ``exporter="dynamo"``
selects the other one.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np
import torch
from torch import nn

from ..errors import EdgeqError, choice_error, first_line
from ..fileio import atomic_path
from ..models.checkpoint import Checkpoint, load
from ..runtime.digest import model_sha256, seal
from ..runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, metadata_props
from ..runtime.spec import ModelSpec
from ..version import __version__
from .fold import fold_batchnorm

DEFAULT_OPSET = 17
MIN_OPSET = 13
TORCHSCRIPT_MAX_OPSET = 20
EXPORTERS = ("torchscript", "dynamo")
DEFAULT_TOLERANCE = 1e-4  # of the output range
BATCH_AXIS = "batch"
_BIG_STEP_MACS = 50e9  # per K-rotation step; above this, parity runs on a small batch


@dataclass(frozen=True)
class ExportOptions:
    """How a module is exported: the ONNX ``opset``, the ``exporter`` (``torchscript`` or ``dynamo``),
    the parity check's largest batch (None: all K rotations, 2 for a very large step) and its
    ``tolerance`` (a fraction of the output range)."""

    opset: int = DEFAULT_OPSET
    exporter: str = "torchscript"
    parity_batch: Optional[int] = None
    tolerance: float = DEFAULT_TOLERANCE


@dataclass(frozen=True)
class Parity:
    """ONNX Runtime vs torch on realistic inputs."""

    batch_sizes: List[int]
    max_abs: float  # max |ort - torch|
    max_rel: float  # max_abs / output_range
    output_range: float  # max - min of torch's output
    tolerance: float  # allowed max_rel

    @property
    def ok(self) -> bool:
        return self.max_rel <= self.tolerance

    def describe(self) -> str:
        return (
            f"parity vs torch (batches {'+'.join(str(b) for b in self.batch_sizes)}): max abs error "
            f"{self.max_abs:.3g}, relative to output range {self.output_range:.3g}: {self.max_rel:.3g} "
            f"(tolerance {self.tolerance:g}) {'ok' if self.ok else 'FAILED'}"
        )


@dataclass
class ExportResult:
    path: Path
    spec: ModelSpec
    info: Dict[str, Any]
    parity: Parity
    folded: int
    affine: int
    seconds: float
    ops: Dict[str, int] = field(default_factory=dict)

    def describe(self) -> str:
        lines = [
            f"wrote {self.path} ({self.spec.arch}, fp32, opset {self.info['opset']}, "
            f"{self.info['exporter']} exporter, {self.path.stat().st_size / 1e6:.1f} MB, "
            f"{self.seconds:.1f} s)",
            f"BatchNorm: {self.folded} folded into convs, {self.affine} as per-channel affine; 0 "
            "BatchNormalization nodes",
            "ops: " + ", ".join(f"{k} {v}" for k, v in sorted(self.ops.items())),
            "onnx.checker (full_check): ok",
            self.parity.describe(),
        ]
        return "\n".join(lines)


def default_output(checkpoint: Union[str, Path]) -> Path:
    """``export/<checkpoint stem>.onnx``."""
    return Path("export") / (Path(checkpoint).stem + ".onnx")


def export_onnx(
    checkpoint: Union[str, Path, Checkpoint],
    output: Optional[Union[str, Path]] = None,
    opset: int = DEFAULT_OPSET,
    exporter: str = "torchscript",
    parity_batch: Optional[int] = None,
    tolerance: float = DEFAULT_TOLERANCE,
) -> ExportResult:
    """Export an edgeq checkpoint (or bare VPG snapshot) to a checked, parity-tested ONNX file."""
    if output is not None:
        check_options(output, opset, exporter, tolerance)
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load(checkpoint)
    if output is None:
        if ckpt.path is None:
            raise EdgeqError("give an output path for a checkpoint that was not loaded from a file")
        output = default_output(ckpt.path)
    model = ckpt.build_model(eval_mode=True)
    options = ExportOptions(opset, exporter, parity_batch, tolerance)
    return export_module(model, ckpt.spec, output, ckpt.sha256, options)


def export_module(
    model: nn.Module,
    spec: ModelSpec,
    output: Union[str, Path],
    source_sha256: str = "",
    options: Optional[ExportOptions] = None,
) -> ExportResult:
    """Export a torch module taking ``(N, 4, R, R)`` to ``(N, 2, o, o)``, with ``spec``'s metadata,
    as ``options`` say (None: the defaults)."""
    import onnx

    options = options or ExportOptions()
    opset, exporter, parity_batch, tolerance = (
        options.opset,
        options.exporter,
        options.parity_batch,
        options.tolerance,
    )

    output = check_options(output, opset, exporter, tolerance)
    t0 = time.perf_counter()
    model = model.eval()
    macs = _macs_per_image(model, spec)
    folded_model, report = fold_batchnorm(model)
    info = {
        "precision": "fp32",
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        "macs_per_image": int(macs),
        "edgeq_version": __version__,
        "source_sha256": source_sha256,
        "arch": spec.arch,
        "opset": opset,
        "exporter": exporter,
        "batchnorm_folded": report.folded,
        "batchnorm_affine": report.affine,
    }
    if parity_batch is None:
        parity_batch = spec.num_rotations if macs * spec.num_rotations <= _BIG_STEP_MACS else 2
    parity_batch = max(1, min(int(parity_batch), spec.num_rotations))
    with atomic_path(output) as tmp:
        _torch_export(folded_model, spec, tmp, opset, exporter)
        proto = onnx.load(str(tmp))
        _inline_constant_identities(proto)
        ops = _check_graph(proto, output)
        del proto.metadata_props[:]
        for key, value in metadata_props(spec, info).items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        proto.doc_string = f"edgeq {spec.arch} fp32"
        graph_digest = seal(proto)
        onnx.save(proto, str(tmp))
        if model_sha256(tmp.read_bytes()) != graph_digest:
            raise EdgeqError(f"{output}: the written graph does not match its digest; nothing written")
        try:
            onnx.checker.check_model(str(tmp), full_check=True)
        except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
            raise EdgeqError(f"exported model fails onnx.checker: {first_line(e)}") from None
        parity = check_parity(model, tmp, spec, parity_batch, tolerance)
        if not parity.ok:
            raise EdgeqError(f"export of {spec.arch} failed its {parity.describe()}; nothing written")
    return ExportResult(
        output, spec, info, parity, report.folded, report.affine, time.perf_counter() - t0, ops
    )


def max_opset(exporter: str) -> int:
    """Newest opset the exporter writes: TorchScript's table ends at 20; dynamo follows onnx."""
    if exporter == "torchscript":
        return TORCHSCRIPT_MAX_OPSET
    import onnx

    return int(onnx.defs.onnx_opset_version())


def check_options(output: Union[str, Path], opset: Any, exporter: Any, tolerance: Any) -> Path:
    """One-line errors for export options, before any work; returns the output path."""
    if exporter not in EXPORTERS:
        raise choice_error("exporter", exporter, EXPORTERS)
    top = max_opset(exporter)
    if isinstance(opset, bool) or not isinstance(opset, int) or not MIN_OPSET <= opset <= top:
        raise EdgeqError(
            f"opset {opset!r} is not supported by the {exporter} exporter; use {MIN_OPSET} .. {top} "
            "(TensorRT 8.5 reads <= 17)"
        )
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or tolerance != tolerance:
        raise EdgeqError(f"tolerance {tolerance!r} is not accepted; expected a fraction of the output range")
    output = Path(output)
    if output.suffix != ".onnx":
        raise EdgeqError(f"output '{output}' must end in .onnx")
    return output


def _macs_per_image(model: nn.Module, spec: ModelSpec) -> int:
    """The zoo's exact count for a zoo model (counting VPG means a 92 GMAC forward pass), else counted."""
    from ..models.counting import count
    from ..models.registry import find

    info = find(lambda i: i.name == spec.arch)
    if info is not None and info.input_size == spec.input_size and _is_zoo_instance(model, spec.arch):
        return info.exact_macs
    return count(model, spec.input_size).macs


def _is_zoo_instance(model: nn.Module, arch: str) -> bool:
    from ..models import FCN, VPGNet, model_info

    info = model_info(arch)
    if info.family == "vpg":
        return isinstance(model, VPGNet)
    return isinstance(model, FCN) and f"fcn-{model.input_size}-{model.num_layers}l" == arch


def _torch_export(model: nn.Module, spec: ModelSpec, path: Path, opset: int, exporter: str) -> None:
    import warnings

    example = torch.zeros(2, 4, spec.input_size, spec.input_size)
    kw: Dict[str, Any] = dict(input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], opset_version=opset)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        with torch.no_grad():
            if exporter == "torchscript":
                kw["dynamic_axes"] = {INPUT_NAME: {0: BATCH_AXIS}, OUTPUT_NAME: {0: BATCH_AXIS}}
                torch.onnx.export(model, (example,), str(path), dynamo=False, **kw)
            else:
                import contextlib
                import io

                batch = torch.export.Dim(BATCH_AXIS, min=1, max=4096)
                with contextlib.redirect_stdout(io.StringIO()):  # its progress chatter
                    torch.onnx.export(
                        model,
                        (example,),
                        str(path),
                        dynamo=True,
                        external_data=False,
                        dynamic_shapes=({0: batch},),
                        **kw,
                    )


def _inline_constant_identities(proto: Any) -> None:
    """Drop ``Identity`` nodes that alias an initializer (the TorchScript exporter's deduplication
    of equal weights, e.g. the all-zero biases of untrained folded convs): the output name gets
    its own copy of the tensor, so the graph is plain Conv/Relu."""
    inits = {t.name: t for t in proto.graph.initializer}
    keep = []
    for node in proto.graph.node:
        if node.op_type == "Identity" and len(node.input) == 1 and node.input[0] in inits:
            copy_ = proto.graph.initializer.add()
            copy_.CopyFrom(inits[node.input[0]])
            copy_.name = node.output[0]
        else:
            keep.append(node)
    if len(keep) != len(proto.graph.node):
        del proto.graph.node[:]
        proto.graph.node.extend(keep)


def _check_graph(proto: Any, where: Path) -> Dict[str, int]:
    """Op histogram; refuses BatchNormalization nodes, wrong names or a fixed batch axis."""
    ops: Dict[str, int] = {}
    for node in proto.graph.node:
        ops[node.op_type] = ops.get(node.op_type, 0) + 1
    if ops.get("BatchNormalization"):
        raise EdgeqError(f"{where}: {ops['BatchNormalization']} BatchNormalization node(s) survived folding")
    ins = [i.name for i in proto.graph.input]
    outs = [o.name for o in proto.graph.output]
    if ins != [INPUT_NAME] or outs != [OUTPUT_NAME]:
        raise EdgeqError(
            f"{where}: graph inputs {ins} / outputs {outs}; expected [{INPUT_NAME}] / [{OUTPUT_NAME}]"
        )
    for value in (proto.graph.input[0], proto.graph.output[0]):
        dim0 = value.type.tensor_type.shape.dim[0]
        if dim0.dim_param != BATCH_AXIS:
            raise EdgeqError(
                f"{where}: '{value.name}' has a fixed batch axis ({dim0.dim_value}); expected dynamic"
            )
    return ops


def parity_inputs(spec: ModelSpec, batch: int, seed: int = 0) -> np.ndarray:
    """``batch`` preprocessed rotations of a synthetic tabletop, as inference would feed them."""
    from ..data.synth import SynthSource
    from ..runtime.preprocess import Preprocessor

    src = SynthSource(1, seed, spec.heightmap_size, spec.resolution, spec.workspace)
    x = Preprocessor(spec)(*src[0])
    pick = np.linspace(0, spec.num_rotations - 1, batch).round().astype(int)
    return np.ascontiguousarray(x[pick])


def check_parity(model: nn.Module, onnx_path: Path, spec: ModelSpec, batch: int, tolerance: float) -> Parity:
    """Run torch and ONNX Runtime on the same realistic inputs at batch sizes ``batch`` and 1."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    sizes = [batch] if batch == 1 else [batch, 1]
    x = parity_inputs(spec, batch)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    outs = [sess.run([OUTPUT_NAME], {INPUT_NAME: x})[0]]
    if batch > 1:
        outs.append(sess.run([OUTPUT_NAME], {INPUT_NAME: x[-1:]})[0])
        refs = [ref, ref[-1:]]
    else:
        refs = [ref]
    want = (batch, 2, spec.output_size, spec.output_size)
    if tuple(ref.shape) != want:
        raise EdgeqError(
            f"{spec.arch}: the model returns {tuple(ref.shape)} on a ({batch}, 4, {spec.input_size}, "
            f"{spec.input_size}) batch but its spec needs {want}; the spec does not fit the architecture"
        )
    for o, r in zip(outs, refs):
        if o.shape != r.shape:
            raise EdgeqError(f"{onnx_path}: ONNX Runtime returned {o.shape}, torch {r.shape}")
    max_abs = max(float(np.abs(o - r).max()) for o, r in zip(outs, refs))
    rng = float(ref.max() - ref.min()) or max(float(np.abs(ref).max()), 1.0)
    return Parity(sizes, max_abs, max_abs / rng, rng, tolerance)


def result_dict(result: ExportResult) -> Dict[str, Any]:
    """JSON-friendly summary (for --json outputs and logs)."""
    d = {"path": str(result.path), "arch": result.spec.arch, "seconds": result.seconds, "ops": result.ops}
    d["parity"] = asdict(result.parity)
    d["info"] = result.info
    return d
