"""The activation ranges a calibration keeps when it dies, so that its rerun skips the calibration pass.

``edgeq calibrate`` has two long stages before its file is written: the policy-state rollouts
(cached beside the model by :mod:`edgeq.data.policy_states`, as soon as each stream is rolled
out) and the activation ranges of the calibration pass (ORT's calibration tensors). The ranges
are kept beside the output as ``<output stem>.calib-<key>.ranges.json`` (written atomically),
where ``<key>`` is a SHA-256 of everything they depend on: the fp32 model's bytes, the range
method, the activation type, the calibration heightmaps (their source and indices), the rotations
per heightmap and the ONNX Runtime version. A rerun with the same inputs reuses them and skips the
calibration pass; any change gives another key. They are removed once the output is written.
Nothing here lives in the run's scratch folder, which goes with the run.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any, List, Sequence, Tuple

from .fileio import file_sha256

RANGES_RE = r"\.calib-[0-9a-f]{16}\.ranges\.json$"


def ranges_key(model: Path, calib: Tuple[Any, Sequence[int]], options: Any) -> str:
    """16 hex digits naming one calibration pass (model bytes, method, activations, data, ORT)."""
    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:  # pragma: no cover - calibrate needs it
        ort = "?"
    source, indices = calib
    facts = {
        "model": file_sha256(model),
        "method": options.method,
        "activations": options.act_type,
        "data": getattr(source, "description", type(source).__name__),
        "indices": [int(i) for i in indices],
        "onnxruntime": ort,
        "rotations": getattr(options, "calib_rotations", None),
        "format": 2,
    }
    return hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest()[:16]


def ranges_cache(model: Path, output: Path, calib: Tuple[Any, Sequence[int]], options: Any) -> Path:
    """Where the calibration pass of ``model`` for ``output`` keeps its ranges (beside ``output``)."""
    output = Path(output)
    return output.with_name(f"{output.stem}.calib-{ranges_key(Path(model), calib, options)}.ranges.json")


def ranges_pattern(output: Path) -> str:
    """The names (a regular expression) the kept ranges of ``output`` take beside it, whatever the
    key: what the output guard refuses an input or another output to be named, and what
    :func:`forget_ranges` removes."""
    return "^" + re.escape(Path(output).stem) + RANGES_RE


def forget_ranges(output: Path) -> List[Path]:
    """Remove the kept ranges of ``output`` (after it was written); returns what was removed."""
    output = Path(output)
    pattern = re.compile(ranges_pattern(output))
    removed = []
    try:
        names = [p for p in output.parent.iterdir() if pattern.match(p.name)]
    except OSError:
        return removed
    for p in names:
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    return removed
