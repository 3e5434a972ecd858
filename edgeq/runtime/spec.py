"""The model spec: everything a deployed policy needs besides its weights.

A :class:`ModelSpec` travels with the model: inside the edgeq checkpoint (``.pt``), in the ONNX
metadata (key ``edgeq.spec``, JSON), and beside TensorRT engines. The runtime reads nothing else,
so an exported file alone is enough to turn a heightmap into an action.

Defaults are VPG's simulation values (docs/design.md §2). Torch-free and Python 3.8 compatible:
this module is on the robot's runtime path.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Dict, List, Sequence, Tuple, Union

from ..errors import EdgeqError

SPEC_FORMAT = 1
ONNX_SPEC_KEY = "edgeq.spec"

#: VPG simulation workspace, metres in the robot frame: [[xmin, xmax], [ymin, ymax], [zmin, zmax]].
DEFAULT_WORKSPACE: Tuple[Tuple[float, float], ...] = (
    (-0.724, -0.276),
    (-0.224, 0.224),
    (-0.0001, 0.4),
)
DEFAULT_RESOLUTION = 0.002  # metres per heightmap pixel
DEFAULT_HEIGHTMAP = (224, 224)  # rows (y), cols (x)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PRIMITIVES = ("push", "grasp")  # network output channel order
PUSH_LENGTH = 0.10  # metres, along the rotation angle


#: Sanity bounds: a step's input batch and its Q maps must fit in memory (VPG 640: 105 MB).
MAX_INPUT_SIZE = 2048
MAX_OUTPUT_SIZE = 512
MAX_ROTATIONS = 64
MAX_HEIGHTMAP_SIDE = 4096
MAX_STEP_BYTES = 2 << 30


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    """A finite real number (bools and strings are not)."""
    if isinstance(v, bool) or isinstance(v, str):
        return False
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError, OverflowError):
        return False


def _seq(v: Any, n: int) -> bool:
    return isinstance(v, (list, tuple)) and len(v) == n


def _problems(s: Any) -> List[str]:
    """Every invalid field of a spec, each as 'field value (accepted: ...)'."""
    out: List[str] = []

    def bad(name: str, value: Any, accepted: str) -> None:
        text = repr(value)
        out.append(f"{name} {text[:60] + '...' if len(text) > 60 else text} (accepted: {accepted})")

    def whole(name: str, lo: int, hi: int) -> bool:
        v = getattr(s, name)
        if not _is_int(v) or not lo <= int(v) <= hi:
            bad(name, v, f"a whole number {lo} .. {hi}")
            return False
        return True

    if not isinstance(s.arch, str) or not s.arch.strip():
        bad("arch", s.arch, "a model name, e.g. fcn-160-4l")
    ok_in = whole("input_size", 1, MAX_INPUT_SIZE)
    if whole("output_size", 1, MAX_OUTPUT_SIZE) and ok_in and s.output_size > s.input_size:
        bad("output_size", s.output_size, f"at most input_size ({s.input_size})")
    ok_k = whole("num_rotations", 1, MAX_ROTATIONS)
    if not _seq(s.primitives, 2) or tuple(s.primitives) != PRIMITIVES:
        bad("primitives", s.primitives, f"exactly {list(PRIMITIVES)}")
    if not _seq(s.color_mean, 3) or not all(_is_num(x) for x in s.color_mean):
        bad("color_mean", s.color_mean, "3 finite numbers (R, G, B)")
    if not _seq(s.color_std, 3) or not all(_is_num(x) and float(x) > 0 for x in s.color_std):
        bad("color_std", s.color_std, "3 finite numbers > 0 (R, G, B)")
    if not _is_num(s.depth_mean):
        bad("depth_mean", s.depth_mean, "a finite number of metres")
    if not _is_num(s.depth_std) or float(s.depth_std) <= 0:
        bad("depth_std", s.depth_std, "a finite number of metres > 0")
    hm = s.heightmap_size
    ok_hm = _seq(hm, 2) and all(_is_int(x) and 1 <= int(x) <= MAX_HEIGHTMAP_SIDE for x in hm)
    if not ok_hm:
        bad("heightmap_size", hm, f"2 whole numbers 1 .. {MAX_HEIGHTMAP_SIDE} (rows, cols)")
    if not _is_num(s.resolution) or float(s.resolution) <= 0:
        bad("resolution", s.resolution, "a finite number of metres per pixel > 0")
    ws = s.workspace
    if not _seq(ws, 3) or not all(
        _seq(p, 2) and all(_is_num(x) for x in p) and float(p[0]) < float(p[1]) for p in ws
    ):
        bad("workspace", ws, "3 pairs [min, max] of finite metres with min < max (x, y, z)")
    if not isinstance(s.align_corners, bool):
        bad("align_corners", s.align_corners, "true or false")
    if not _is_num(s.push_length) or float(s.push_length) < 0:
        bad("push_length", s.push_length, "a finite number of metres >= 0")
    if not isinstance(s.extra, dict):
        bad("extra", s.extra, "a mapping")
    if ok_in and ok_k:
        batch = 4 * s.num_rotations * 4 * s.input_size**2
        if batch > MAX_STEP_BYTES:
            bad(
                "input_size",
                s.input_size,
                f"a size whose {s.num_rotations}-rotation batch fits in {MAX_STEP_BYTES >> 30} GB (needs "
                f"{batch / 2**30:.1f} GB)",
            )
    if ok_hm and ok_k:
        q = 4 * 2 * s.num_rotations * int(hm[0]) * int(hm[1])
        if q > MAX_STEP_BYTES:
            bad(
                "heightmap_size",
                hm,
                f"a size whose Q maps fit in {MAX_STEP_BYTES >> 30} GB (needs {q / 2**30:.1f} GB)",
            )
    return out


def pad_size(height: int, width: int) -> int:
    """Side P of the square the heightmap is padded to, so no rotation clips it (224 -> 320)."""
    return int(math.ceil(max(height, width) * math.sqrt(2) / 32.0) * 32)


@dataclass(frozen=True)
class ModelSpec:
    """Input/output contract of one push-and-grasp Q-network."""

    arch: str = "fcn-160-4l"
    input_size: int = 160  # R: side of the square network input
    output_size: int = 20  # side of the coarse Q map the network returns
    num_rotations: int = 16
    primitives: Tuple[str, ...] = PRIMITIVES
    color_mean: Tuple[float, float, float] = IMAGENET_MEAN
    color_std: Tuple[float, float, float] = IMAGENET_STD
    depth_mean: float = 0.01  # metres; normalised depth = (d - depth_mean) / depth_std
    depth_std: float = 0.03
    heightmap_size: Tuple[int, int] = DEFAULT_HEIGHTMAP
    resolution: float = DEFAULT_RESOLUTION
    workspace: Tuple[Tuple[float, float], ...] = DEFAULT_WORKSPACE
    # VPG ran on PyTorch 0.3, whose affine_grid / grid_sample / bilinear Upsample had only the
    # behaviour later called align_corners=True. VPG-trained weights need the same convention.
    align_corners: bool = True
    push_length: float = PUSH_LENGTH
    extra: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problems = _problems(self)
        if problems:
            raise EdgeqError("invalid model spec: " + "; ".join(problems))
        # plain tuples of plain numbers from here on (JSON lists, numpy scalars)
        set_ = object.__setattr__
        set_(self, "primitives", tuple(str(p) for p in self.primitives))
        set_(self, "color_mean", tuple(float(x) for x in self.color_mean))
        set_(self, "color_std", tuple(float(x) for x in self.color_std))
        set_(self, "heightmap_size", tuple(int(x) for x in self.heightmap_size))
        set_(self, "workspace", tuple((float(lo), float(hi)) for lo, hi in self.workspace))
        for name in ("depth_mean", "depth_std", "resolution", "push_length"):
            set_(self, name, float(getattr(self, name)))

    # -- derived ---------------------------------------------------------------------------
    @property
    def pad_size(self) -> int:
        """P: the heightmap is padded to P x P before resampling to the network input size."""
        return pad_size(*self.heightmap_size)

    @property
    def rotation_angles_deg(self) -> List[float]:
        return [k * 360.0 / self.num_rotations for k in range(self.num_rotations)]

    # -- (de)serialisation -----------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["format"] = SPEC_FORMAT
        for k, v in list(d.items()):
            if isinstance(v, tuple):
                d[k] = [list(x) if isinstance(x, tuple) else x for x in v]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> ModelSpec:
        if not isinstance(d, dict):
            raise EdgeqError(f"model spec must be a mapping, got {type(d).__name__}")
        fmt = d.get("format", SPEC_FORMAT)
        if fmt != SPEC_FORMAT:
            raise EdgeqError(f"model spec format {fmt!r} is not supported (this edgeq reads {SPEC_FORMAT})")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names - {"format"})
        if unknown:
            raise EdgeqError(f"unknown model spec field(s) {unknown}; valid: {sorted(names)}")
        kw = {k: v for k, v in d.items() if k != "format"}
        try:
            return cls(**kw)
        except TypeError as e:  # cannot happen for known names; kept as a one-line error
            raise EdgeqError(f"invalid model spec: {e}") from None

    @classmethod
    def from_json(cls, text: str) -> ModelSpec:
        try:
            d = json.loads(text)
        except ValueError as e:
            raise EdgeqError(f"model spec is not valid JSON: {e}") from None
        return cls.from_dict(d)

    def replace(self, **changes: Any) -> ModelSpec:
        d = asdict(self)
        d.update(changes)
        return type(self).from_dict(d)


Dims = Sequence[Union[int, str, None]]


def check_io(
    spec: ModelSpec,
    inputs: Sequence[Tuple[str, Dims]],
    outputs: Sequence[Tuple[str, Dims]],
    input_name: str,
    where: str,
) -> bool:
    """Check a model graph's inputs and outputs (name, dims; str/None = dynamic) against ``spec``.

    One input named ``input_name`` of ``(K or dynamic, 4, R, R)``, one output of
    ``(K or dynamic, 2, o, o)``. Returns whether every dim but the batch is static; when not, the
    caller runs a probe batch to finish the check.
    """
    if len(inputs) != 1 or len(outputs) != 1:
        raise EdgeqError(
            f"{where}: graph has {len(inputs)} input(s) {[n for n, _ in inputs]} and {len(outputs)} "
            f"output(s); an edgeq model has 1 input '{input_name}' (K, 4, R, R) and 1 output (K, 2, o, o)"
        )
    (name, idims), (_, odims) = inputs[0], outputs[0]
    if name != input_name:
        raise EdgeqError(f"{where}: graph input is '{name}'; its edgeq metadata says '{input_name}'")
    k, r, o = spec.num_rotations, spec.input_size, spec.output_size
    static = True
    for what, dims, want in (("input", idims, (k, 4, r, r)), ("output", odims, (k, 2, o, o))):
        dims = list(dims) if dims is not None else []
        if len(dims) != 4:
            raise EdgeqError(
                f"{where}: graph {what} has rank {len(dims)} {tuple(dims)}; the spec needs rank 4 {want}"
            )
        for i, (d, w) in enumerate(zip(dims, want)):
            if not isinstance(d, int) or isinstance(d, bool) or d <= 0:
                static = static and i == 0
            elif d != w:
                shown = tuple(d if isinstance(d, int) else "?" for d in dims)
                raise EdgeqError(
                    f"{where}: graph {what} shape {shown} does not match its spec {want} "
                    f"(input_size {r}, output_size {o}, num_rotations {k})"
                )
    return static
