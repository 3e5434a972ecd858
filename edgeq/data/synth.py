"""Synthetic tabletop heightmaps: VPG's toy blocks, random colours and poses, true heights.

Why: calibration and fidelity checks need realistic heightmaps on a fresh clone, before any
simulator run or robot log exists. Each scene holds 1-12 of the seven block shapes (cube, long
box, cylinder, triangular prism, half-cylinder, hexagonal prism, slab; VPG-sized, 2.5-6 cm),
resting on the table or on a flat block top, at random yaw, in VPG's colours; half of the scenes
are clustered so blocks touch. Heights are exact (flat tops, cylinder and prism profiles), cells
are VPG's (224 x 224 at 2 mm, rows y, columns x, the VPG workspace), empty cells are the table.

Scene ``i`` of seed ``s`` is a pure function of ``(s, i)``: :class:`SynthSource` renders any item
on demand in any order, the same on every machine. Torch-free, numpy only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from .source import Heightmap, HeightmapSource

SHAPES = ("cube", "long-box", "cylinder", "triangular-prism", "half-cylinder", "hexagonal-prism", "slab")
#: VPG's block colours (Tableau 10, RGB).
PALETTE = (
    (78, 121, 167), (89, 161, 79), (156, 117, 95), (242, 142, 43), (237, 201, 72),
    (186, 176, 172), (255, 87, 89), (176, 122, 161), (118, 183, 178), (255, 157, 167),
)
TABLE_RGB = (64, 64, 64)  # empty cells, as edgeq.sim renders the table
MAX_OBJECTS = 12

# A profile maps local coordinates (u along the block's long axis, v across) to
# (inside mask, height above the block's base, slope magnitude for shading).
Profile = Callable[[np.ndarray, np.ndarray], Tuple[np.ndarray, np.ndarray, np.ndarray]]


def _box(a: float, b: float, h: float) -> Profile:
    def f(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        inside = (np.abs(u) <= a / 2) & (np.abs(v) <= b / 2)
        return inside, np.full(u.shape, h), np.zeros(u.shape)

    return f


def _polygon(radius: float, n: int, h: float, phase: float = 0.0) -> Profile:
    """Upright regular n-gon prism (flat top at h): inside all n edge half-planes."""
    apothem = radius * math.cos(math.pi / n)

    def f(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        inside = np.ones(u.shape, dtype=bool)
        for i in range(n):
            a = phase + (2 * i + 1) * math.pi / n  # outward normal of edge i
            inside &= u * math.cos(a) + v * math.sin(a) <= apothem
        return inside, np.full(u.shape, h), np.zeros(u.shape)

    return f


def _disc(r: float, h: float) -> Profile:
    def f(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        return u * u + v * v <= r * r, np.full(u.shape, h), np.zeros(u.shape)

    return f


def _lying_round(length: float, r: float, full: bool) -> Profile:
    """Cylinder (full) or half-cylinder (flat face down) lying along u: round top across v."""

    def f(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= r)
        c = np.sqrt(np.clip(r * r - v * v, 0.0, None))
        slope = np.abs(v) / np.maximum(c, 1e-4)
        return inside, (r + c) if full else c, slope

    return f


def _tent(length: float, side: float) -> Profile:
    """Triangular prism lying on a rectangular face: a ridge along u."""
    peak = side * math.sqrt(3) / 2

    def f(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= side / 2)
        return inside, peak * (1.0 - np.abs(v) / (side / 2)), np.full(u.shape, peak / (side / 2))

    return f


def make_profile(shape: str, rng: np.random.Generator) -> Tuple[Profile, float]:
    """(profile, footprint radius) of one block of ``shape`` in a random resting pose."""
    s = float(rng.uniform(0.9, 1.15))
    if shape == "cube":
        a = 0.03 * s
        return _box(a, a, a), a * 0.71
    if shape == "long-box":
        return _box(0.06 * s, 0.025 * s, 0.025 * s), 0.033 * s
    if shape == "slab":
        return _box(0.05 * s, 0.04 * s, 0.012 * s), 0.032 * s
    if shape == "cylinder":
        r, length = 0.015 * s, 0.04 * s
        if rng.random() < 0.5:
            return _disc(r, length), r
        return _lying_round(length, r, full=True), 0.025 * s
    if shape == "half-cylinder":
        return _lying_round(0.04 * s, 0.02 * s, full=False), 0.029 * s
    if shape == "triangular-prism":
        side, length = 0.035 * s, 0.04 * s
        if rng.random() < 0.5:
            return _polygon(side / math.sqrt(3), 3, length), side / math.sqrt(3)
        return _tent(length, side), 0.027 * s
    if shape == "hexagonal-prism":
        return _polygon(0.018 * s, 6, 0.025 * s), 0.018 * s
    raise ValueError(f"unknown shape {shape!r}")


def _colour(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.75:
        base = np.array(PALETTE[int(rng.integers(len(PALETTE)))], dtype=np.float64)
        return np.clip(base + rng.uniform(-18, 18, 3), 0, 255)
    return rng.uniform(20, 255, 3)


def render_scene(
    rng: np.random.Generator,
    num_objects: Optional[int] = None,
    size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
    resolution: float = DEFAULT_RESOLUTION,
    workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE,
) -> Heightmap:
    """One random tabletop: color uint8 (H, W, 3) RGB and depth float32 (H, W) metres."""
    rows, cols = size
    (xmin, xmax), (ymin, ymax), _ = workspace
    xs = xmin + (np.arange(cols) + 0.5) * resolution
    ys = ymin + (np.arange(rows) + 0.5) * resolution
    depth = np.zeros((rows, cols))
    color = np.empty((rows, cols, 3))
    color[:] = np.clip(np.array(TABLE_RGB) + rng.uniform(-8, 8), 0, 255)
    n = int(num_objects if num_objects is not None else rng.integers(1, MAX_OBJECTS + 1))
    clustered = rng.random() < 0.5
    margin = 0.04
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    centres = [(cx + rng.uniform(-0.08, 0.08), cy + rng.uniform(-0.08, 0.08)) for _ in range(int(rng.integers(1, 4)))]
    for _ in range(n):
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        profile, radius = make_profile(shape, rng)
        rgb = _colour(rng)
        for _try in range(30):
            if clustered:
                ox, oy = centres[int(rng.integers(len(centres)))]
                x0, y0 = ox + rng.normal(0, 0.03), oy + rng.normal(0, 0.03)
            else:
                x0, y0 = rng.uniform(xmin + margin, xmax - margin), rng.uniform(ymin + margin, ymax - margin)
            if not (xmin + radius <= x0 <= xmax - radius and ymin + radius <= y0 <= ymax - radius):
                continue
            c0, c1 = np.searchsorted(xs, [x0 - radius, x0 + radius])
            r0, r1 = np.searchsorted(ys, [y0 - radius, y0 + radius])
            yaw = rng.uniform(0, math.pi)
            dx, dy = xs[c0:c1][None, :] - x0, ys[r0:r1][:, None] - y0
            u = math.cos(yaw) * dx + math.sin(yaw) * dy
            v = -math.sin(yaw) * dx + math.cos(yaw) * dy
            inside, h, slope = profile(u, v)
            if not inside.any():
                continue
            below = depth[r0:r1, c0:c1][inside]
            base = 0.0
            if below.max() > 0:
                # Overlap: stack on a flat block top now and then, otherwise try another spot.
                if below.min() > 0 and np.ptp(below) < 0.003 and rng.random() < 0.3:
                    base = float(below.max())
                else:
                    continue
            top = base + h
            win = inside & (top > depth[r0:r1, c0:c1])
            shade = 1.0 / np.sqrt(1.0 + slope * slope)
            depth[r0:r1, c0:c1][win] = top[win]
            color[r0:r1, c0:c1][win] = (rgb[None, :] * (0.55 + 0.45 * shade[win])[:, None])
            break
    return np.rint(color).astype(np.uint8), depth.astype(np.float32)


class SynthSource(HeightmapSource):
    """``count`` synthetic tabletops of ``seed``; item ``i`` is rendered on demand from ``(seed, i)``."""

    def __init__(
        self,
        count: int,
        seed: int = 0,
        size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
        resolution: float = DEFAULT_RESOLUTION,
        workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE,
    ) -> None:
        from ..errors import EdgeqError

        if count < 1:
            raise EdgeqError(f"number of synthetic heightmaps {count} must be >= 1")
        self.count = int(count)
        self.seed = int(seed)
        self.size = (int(size[0]), int(size[1]))
        self.resolution = float(resolution)
        self.workspace = tuple(tuple(float(x) for x in p) for p in workspace)
        self.description = f"synthetic tabletops (seed {self.seed})"

    def __len__(self) -> int:
        return self.count

    def _load(self, index: int) -> Heightmap:
        rng = np.random.default_rng([self.seed, index])
        return render_scene(rng, size=self.size, resolution=self.resolution, workspace=self.workspace)

    def name_of(self, index: int) -> str:
        return f"synth-{self.seed}#{index}"


def synth_scenes(n: int, seed: int = 0) -> List[Heightmap]:
    """The first ``n`` scenes of ``seed``, as a list (handy for tests and parity checks)."""
    src = SynthSource(n, seed)
    return [src[i] for i in range(n)]


def write_synth(folder: Union[str, Path], n: int, seed: int = 0, fmt: str = "npz", progress: bool = False) -> Path:
    """Write the first ``n`` scenes of ``seed`` into a new (or empty) ``folder`` as npz or a VPG log."""
    from ..errors import EdgeqError
    from ..progress import progress_bar
    from .readers import check_format, write_heightmaps

    folder = Path(folder)
    check_format(fmt)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise EdgeqError(f"output '{folder}' exists and is not an empty folder; choose a new folder")
    src = SynthSource(n, seed)
    with progress_bar(f"synth seed {seed}", n, progress) as advance:

        def scenes() -> Iterator[Heightmap]:
            for i in range(n):
                yield src[i]
                advance(1)

        return write_heightmaps(folder, scenes(), fmt)
