"""The facts an engine was built with, in a JSON sidecar ``<engine>.json``. Torch-free, Py 3.8.

A TensorRT engine runs only with the TensorRT version and on the kind of device that built it;
deserialising it elsewhere fails deep inside TensorRT, or worse, runs with the wrong spec. edgeq
writes the build facts beside every engine and checks them before loading, so a mismatch is a
one-line :class:`~edgeq.errors.EdgeqError` saying what differs and how to rebuild.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

from ...errors import EdgeqError
from ...fileio import atomic_write_text
from ..spec import ModelSpec

SIDECAR_FORMAT = "edgeq-trt-engine"
SIDECAR_VERSION = 1
PRECISIONS = ("fp16", "int8", "fp32")  # fp32: TF32 off (the cells graph's engine)
INT8_MODES = ("explicit", "implicit")
#: Sidecar fields an older edgeq did not write (their defaults hold).
OPTIONAL = ("input_name", "output_name", "input_shape", "calibration", "profile", "output_shape", "rebuild")
MAX_DIMS = 8


def _profile_entry(p: Any) -> bool:
    """One profile entry: ``{"name": str, "min"/"opt"/"max": shapes of one rank, min <= opt <= max}``."""
    if not isinstance(p, dict) or not isinstance(p.get("name"), str) or not p["name"]:
        return False
    shapes = [p.get(k) for k in ("min", "opt", "max")]
    if not all(isinstance(x, list) and 1 <= len(x) <= MAX_DIMS for x in shapes):
        return False
    if len({len(x) for x in shapes}) != 1:
        return False
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for x in shapes for v in x):
        return False
    return all(a <= b <= c for a, b, c in zip(*shapes))


def sidecar_path(engine_path: Union[str, Path]) -> Path:
    """``model.engine`` -> ``model.engine.json``."""
    p = Path(engine_path)
    return p.with_name(p.name + ".json")


@dataclass(frozen=True)
class EngineInfo:
    """Build facts of one serialized engine (what its sidecar holds)."""

    trt_version: str
    device_name: str
    compute_capability: str  # "7.2" on Xavier NX
    precision: str  # fp16 | int8
    int8_mode: Optional[str]  # explicit | implicit | None (fp16)
    dla_core: Optional[int]
    spec: Dict[str, Any]  # ModelSpec.to_dict()
    source_onnx_sha256: str
    edgeq_version: str
    input_name: str = "heightmaps"
    output_name: str = "q"
    input_shape: List[int] = field(default_factory=list)
    calibration: Dict[str, Any] = field(default_factory=dict)  # implicit INT8: images, cache sha256
    #: [min, opt, max] batch of an engine built for a range of batches (a float twin re-scoring
    #: 1..K rotations, ``edgeq build-engine --refine``); [] = the fixed decision batch K
    batch_range: List[int] = field(default_factory=list)
    #: engines of several inputs (the cells graph: crops and masks, ``build-engine --refine``):
    #: its one optimisation profile, one ``{"name", "min", "opt", "max"}`` per input in the graph's
    #: order, the batch axis first; [] = one input of the model spec's shape
    profile: List[Dict[str, Any]] = field(default_factory=list)
    output_shape: List[int] = field(default_factory=list)  # at the profile's max batch (profile engines)
    #: the command that rebuilds this engine (``edgeq build-engine q.onnx --precision int8 --refine 4``
    #: for a twin's or a cells graph's engine); "" = derived from the facts (:func:`rebuild_command`)
    rebuild: str = ""

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise EdgeqError(
                f"engine precision '{self.precision}' is not accepted; valid: {', '.join(PRECISIONS)}"
            )
        if self.precision == "int8" and self.int8_mode not in INT8_MODES:
            raise EdgeqError(f"int8 mode '{self.int8_mode}' is not accepted; valid: {', '.join(INT8_MODES)}")
        if self.precision != "int8" and self.int8_mode is not None:
            raise EdgeqError(f"an {self.precision} engine has no int8 mode (got '{self.int8_mode}')")
        if not isinstance(self.rebuild, str) or len(self.rebuild) > 400:
            raise EdgeqError(f"engine rebuild command {str(self.rebuild)[:40]!r} is not a short text")
        if not isinstance(self.profile, list) or not all(_profile_entry(p) for p in self.profile):
            raise EdgeqError(
                f"engine profile {str(self.profile)[:80]!r} is not a list of inputs, each a name with "
                "min <= opt <= max shapes"
            )

    @property
    def model_spec(self) -> ModelSpec:
        return ModelSpec.from_dict(self.spec)

    @property
    def backend_name(self) -> str:
        return f"trt-{self.precision}"

    def to_json(self) -> str:
        d = asdict(self)
        d["format"] = SIDECAR_FORMAT
        d["version"] = SIDECAR_VERSION
        return json.dumps(d, indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str = "engine sidecar") -> EngineInfo:
        from ..bounds import json_text  # size, nesting and encoding limits first

        d = json_text(text, where)
        if not isinstance(d, dict) or d.get("format") != SIDECAR_FORMAT:
            raise EdgeqError(f"{where} is not an edgeq engine sidecar (no format '{SIDECAR_FORMAT}')")
        if d.get("version") != SIDECAR_VERSION:
            raise EdgeqError(
                f"{where}: sidecar version {d.get('version')!r} not supported (reads {SIDECAR_VERSION})"
            )
        names = {f.name for f in fields(cls)}
        missing = sorted(n for n in names if n not in d and n not in OPTIONAL)
        if missing:
            raise EdgeqError(f"{where} lacks field(s) {missing}")
        kw = {k: v for k, v in d.items() if k in names}
        try:
            return cls(**kw)
        except TypeError as e:
            raise EdgeqError(f"{where}: {e}") from None


def write_engine_info(engine_path: Union[str, Path], info: EngineInfo) -> Path:
    """Write the sidecar of ``engine_path`` atomically; returns its path."""
    path = sidecar_path(engine_path)
    atomic_write_text(path, info.to_json() + "\n")
    return path


def read_engine_info(engine_path: Union[str, Path]) -> EngineInfo:
    """The sidecar of ``engine_path``; one-line error when it or the engine is missing."""
    engine_path = Path(engine_path)
    if not engine_path.is_file():
        raise EdgeqError(f"engine file '{engine_path}' does not exist")
    side = sidecar_path(engine_path)
    if not side.is_file():
        raise EdgeqError(
            f"engine '{engine_path}' has no sidecar '{side.name}' with its build facts; "
            "build engines with 'edgeq build-engine MODEL.onnx'"
        )
    from ..bounds import read_bounded

    return EngineInfo.from_json(read_bounded(side, f"'{side}'"), f"'{side}'")  # type: ignore[arg-type]


def mismatches(
    info: EngineInfo,
    trt_version: Optional[str] = None,
    device_name: Optional[str] = None,
    compute_capability: Optional[str] = None,
    spec: Optional[ModelSpec] = None,
    precision: Optional[str] = None,
) -> List[str]:
    """What differs between the engine's build facts and this machine / request (empty = fine)."""
    out: List[str] = []
    if trt_version is not None and trt_version != info.trt_version:
        out.append(f"TensorRT {info.trt_version} built it, this is TensorRT {trt_version}")
    if compute_capability is not None and compute_capability != info.compute_capability:
        out.append(
            f"built on {info.device_name} (compute {info.compute_capability}), this is "
            f"{device_name or '?'} (compute {compute_capability})"
        )
    elif device_name is not None and device_name != info.device_name:
        out.append(f"built on {info.device_name}, this is {device_name}")
    if spec is not None and spec.to_dict() != info.model_spec.to_dict():
        d_have, d_want = info.model_spec.to_dict(), spec.to_dict()
        keys = sorted(k for k in set(d_have) | set(d_want) if d_have.get(k) != d_want.get(k))
        out.append(f"its model spec differs in {', '.join(keys)}")
    if precision is not None and precision != info.precision:
        out.append(f"it is a {info.precision} engine, not {precision} (use backend '{info.backend_name}')")
    return out


def refine_command(int8_onnx: str, k: Any) -> str:
    """The command that builds an INT8 file's engines with its twin's and cells graph's."""
    return f"edgeq build-engine {int8_onnx} --precision int8 --refine {k}"


def rebuild_command(engine_path: Union[str, Path], info: EngineInfo) -> str:
    """The command that rebuilds this engine: the one its sidecar records, else what its facts
    say (a twin's or a cells graph's engine comes from ``--refine`` on the INT8 file)."""
    if info.rebuild:
        return info.rebuild
    if info.profile or info.batch_range:
        return refine_command("MODEL.int8.onnx", "K")
    stem = Path(engine_path).name
    suffix = f".trt-{info.precision}.engine"
    onnx = stem[: -len(suffix)] + ".onnx" if stem.endswith(suffix) else "MODEL.onnx"
    mode = " --int8-mode implicit" if info.int8_mode == "implicit" else ""
    dla = f" --dla {info.dla_core}" if info.dla_core is not None else ""
    return f"edgeq build-engine {onnx} --precision {info.precision}{mode}{dla}"


def check_engine(engine_path: Union[str, Path], info: EngineInfo, **facts: Any) -> None:
    """Refuse an engine whose build facts differ from ``facts`` (see :func:`mismatches`), naming
    the command that rebuilds it (:func:`rebuild_command`)."""
    problems = mismatches(info, **facts)
    if problems:
        raise EdgeqError(
            f"refusing engine '{Path(engine_path).name}': {'; '.join(problems)}; rebuild it on this machine "
            f"with '{rebuild_command(engine_path, info)}'"
        )
