"""The model spec: everything a deployed policy needs besides its weights.

A :class:`ModelSpec` travels with the model: inside the edgeq checkpoint (``.pt``), in the ONNX
metadata (key ``edgeq.spec``, JSON), and beside TensorRT engines. The runtime reads nothing else,
so an exported file alone is enough to turn a heightmap into an action.

Defaults are VPG's simulation values (DESIGN.md section 2). Torch-free and Python 3.8 compatible:
this module is on the robot's runtime path.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Dict, List, Tuple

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
        problems: List[str] = []
        if self.input_size <= 0:
            problems.append(f"input_size {self.input_size} (> 0 pixels)")
        if self.num_rotations <= 0:
            problems.append(f"num_rotations {self.num_rotations} (>= 1)")
        if len(self.heightmap_size) != 2 or min(self.heightmap_size) <= 0:
            problems.append(f"heightmap_size {self.heightmap_size} (two positive ints)")
        if self.resolution <= 0:
            problems.append(f"resolution {self.resolution} (> 0 m/px)")
        if len(self.workspace) != 3 or any(len(p) != 2 or p[0] >= p[1] for p in self.workspace):
            problems.append(f"workspace {self.workspace} (3 pairs [min, max], min < max)")
        if self.depth_std <= 0 or any(s <= 0 for s in self.color_std):
            problems.append("normalisation std (all > 0)")
        if tuple(self.primitives) != PRIMITIVES:
            problems.append(f"primitives {self.primitives} (exactly {PRIMITIVES})")
        if problems:
            raise EdgeqError("invalid model spec: " + "; ".join(problems))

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
        kw: Dict[str, Any] = {}
        for k, v in d.items():
            if k == "format":
                continue
            if k in ("primitives", "color_mean", "color_std", "heightmap_size"):
                v = tuple(v)
            elif k == "workspace":
                v = tuple(tuple(float(x) for x in pair) for pair in v)
            kw[k] = v
        try:
            return cls(**kw)
        except TypeError as e:  # wrong value types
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
