"""Decision fidelity: does model B choose what model A chooses, and what does B's choice cost A?

For each heightmap both models run the full decision step (:class:`~edgeq.runtime.preprocess.Preprocessor`,
ONNX Runtime, :class:`~edgeq.runtime.postprocess.Postprocessor`) and we measure

- top-1 agreement: the same action (primitive, rotation and pixel);
- near agreement: the same primitive and rotation, pixel within 2 px (Euclidean);
- relative Q regret: ``(Q_A(a*) - Q_A(b*)) / (max Q_A - min Q_A)``: what A loses by executing
  B's action, as a fraction of the range of A's Q volume (0 when they agree);
- max / mean absolute Q error over the full ``(2, K, H, W)`` maps, also relative to A's range.

Torch-free (numpy, OpenCV, ONNX Runtime): it runs where the runtime runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_write_text
from ..runtime.onnx_meta import INPUT_NAME, OUTPUT_NAME, read_spec
from ..runtime.postprocess import Postprocessor
from ..runtime.preprocess import Preprocessor

NEAR_PX = 2.0


@dataclass(frozen=True)
class FidelityReport:
    a: str
    b: str
    source: str
    images: int
    top1: float  # fraction of heightmaps with the same action
    near: float  # same primitive and rotation, pixel within NEAR_PX
    same_primitive: float
    regret_mean: float  # relative Q regret, mean over heightmaps
    regret_p95: float
    regret_max: float
    q_abs_max: float  # max |Q_A - Q_B| over all maps
    q_abs_mean: float
    q_rel_mean: float  # mean |Q_A - Q_B| / range of Q_A, averaged over heightmaps

    def describe(self) -> str:
        return (
            f"decision fidelity of {Path(self.b).name} vs {Path(self.a).name} on {self.images} held-out heightmaps "
            f"({self.source}):\n"
            f"  top-1 action agreement {100 * self.top1:.1f}%, near (same primitive+rotation, <= {NEAR_PX:g} px) "
            f"{100 * self.near:.1f}%, same primitive {100 * self.same_primitive:.1f}%\n"
            f"  relative Q regret mean {self.regret_mean:.4f}, p95 {self.regret_p95:.4f}, max {self.regret_max:.4f}\n"
            f"  |Q error| max {self.q_abs_max:.4g}, mean {self.q_abs_mean:.4g} ({100 * self.q_rel_mean:.2f}% of the Q range)"
        )

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


class _Model:
    """One ONNX model with its spec, run on CPU by ONNX Runtime."""

    def __init__(self, path: Union[str, Path]) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.spec, self.info = read_spec(self.path)
        self.sess = ort.InferenceSession(str(self.path), providers=["CPUExecutionProvider"])
        self.input_name = self.info.get("input_name", INPUT_NAME)
        self.output_name = self.info.get("output_name", OUTPUT_NAME)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        return self.sess.run([self.output_name], {self.input_name: batch})[0]


def full_q(post: Postprocessor, coarse: np.ndarray) -> np.ndarray:
    """``Postprocessor.full_q`` as two plain matrix products (one BLAS call each, ~50x faster
    than numpy's batched matmul over the (2, K) stack)."""
    p, k, o, _ = coarse.shape
    h, w = post.Ay.shape[0], post.Ax.shape[0]
    t = coarse.reshape(p * k * o, o) @ post.Ax.T  # (p*k*o, W): columns upsampled
    t = t.reshape(p * k, o, w).transpose(1, 0, 2).reshape(o, p * k * w)
    q = post.Ay @ t  # (H, p*k*W)
    return np.ascontiguousarray(q.reshape(h, p * k, w).transpose(1, 0, 2)).reshape(p, k, h, w)


def _same_contract(a: _Model, b: _Model) -> None:
    keys = ("input_size", "output_size", "num_rotations", "heightmap_size", "resolution", "workspace", "align_corners")
    diff = [k for k in keys if getattr(a.spec, k) != getattr(b.spec, k)]
    if diff:
        raise EdgeqError(
            f"'{a.path}' and '{b.path}' differ in {', '.join(f'{k} ({getattr(a.spec, k)} vs {getattr(b.spec, k)})' for k in diff)}; "
            "compare models that take the same heightmaps"
        )


def compare(
    a_path: Union[str, Path],
    b_path: Union[str, Path],
    source: Any = None,
    n_images: int = 100,
    seed: int = 0,
    progress: bool = False,
) -> FidelityReport:
    """Decision fidelity of model B against reference A on ``n_images`` heightmaps drawn with ``seed``.

    ``source``: a :class:`~edgeq.data.HeightmapSource`, a data folder, or None for synthetic
    tabletops (seed ``seed + 1000``, so not the scenes a default calibration used).
    """
    from ..data import HeightmapSource, SynthSource, open_source
    from ..progress import progress_bar

    if not isinstance(n_images, int) or n_images < 1:
        raise EdgeqError(f"--images {n_images!r} must be a whole number >= 1")
    a, b = _Model(a_path), _Model(b_path)
    _same_contract(a, b)
    spec = a.spec
    if source is None:
        source = SynthSource(n_images, seed + 1000, spec.heightmap_size, spec.resolution, spec.workspace)
    elif not isinstance(source, HeightmapSource):
        source = open_source(source)
    indices = source.draw(n_images, seed)
    pre, post = Preprocessor(spec), Postprocessor(spec)
    stats: List[ImageStats] = []
    with progress_bar("comparing decisions", len(indices), progress) as advance:
        for i in indices:
            color, depth = source.check(i, spec.heightmap_size)
            x = pre(color, depth)
            stats.append(image_stats(post, depth, a(x), b(x)))
            advance(1)
    return summarize(str(a.path), str(b.path), source.description, stats)


@dataclass(frozen=True)
class ImageStats:
    """Fidelity figures of one heightmap (see :func:`summarize`)."""

    top1: bool
    near: bool
    same_primitive: bool
    regret: float
    abs_max: float
    abs_sum: float
    rel_mean: float
    cells: int


def image_stats(post: Postprocessor, depth: np.ndarray, out_a: np.ndarray, out_b: np.ndarray) -> ImageStats:
    """Compare two networks' outputs ``(K, 2, o, o)`` on one heightmap, through the decision step."""
    act_a, coarse_a = post.decide(out_a, depth)
    act_b, coarse_b = post.decide(out_b, depth)
    qa, qb = full_q(post, coarse_a), full_q(post, coarse_b)
    ka, kb = act_a.key(), act_b.key()
    span = float(qa.max() - qa.min()) or 1.0
    err = np.abs(qa - qb)
    return ImageStats(
        top1=ka == kb,
        near=ka[:2] == kb[:2] and float(np.hypot(ka[2] - kb[2], ka[3] - kb[3])) <= NEAR_PX,
        same_primitive=ka[0] == kb[0],
        regret=(float(qa[ka]) - float(qa[kb])) / span,
        abs_max=float(err.max()),
        abs_sum=float(err.sum(dtype=np.float64)),
        rel_mean=float(err.mean(dtype=np.float64)) / span,
        cells=int(err.size),
    )


def summarize(a: str, b: str, source: str, stats: List[ImageStats]) -> FidelityReport:
    """Aggregate per-heightmap figures into a :class:`FidelityReport`."""
    if not stats:
        raise EdgeqError("no heightmaps to compare")
    r = np.asarray([s.regret for s in stats])
    return FidelityReport(
        a=a, b=b, source=source, images=len(stats),
        top1=float(np.mean([s.top1 for s in stats])),
        near=float(np.mean([s.near for s in stats])),
        same_primitive=float(np.mean([s.same_primitive for s in stats])),
        regret_mean=float(r.mean()), regret_p95=float(np.percentile(r, 95)), regret_max=float(r.max()),
        q_abs_max=max(s.abs_max for s in stats),
        q_abs_mean=sum(s.abs_sum for s in stats) / sum(s.cells for s in stats),
        q_rel_mean=float(np.mean([s.rel_mean for s in stats])),
    )


def compare_cli(
    a_path: Union[str, Path],
    b_path: Union[str, Path],
    data: Optional[Union[str, Path]],
    n_images: int,
    seed: int,
    json_path: Optional[Union[str, Path]] = None,
) -> FidelityReport:
    """:func:`compare` with a progress bar, optionally writing the report as JSON (atomically)."""
    report = compare(a_path, b_path, data, n_images, seed, progress=True)
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(report.to_dict(), indent=2, sort_keys=True) + "\n")
    return report
