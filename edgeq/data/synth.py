"""Synthetic tabletop heightmaps: the simulator's blocks, random colours and poses, true heights.

Why: calibration and fidelity checks need realistic heightmaps on a fresh clone, before any
simulator run or robot log exists. A scene holds 1-12 of the simulator's seven block shapes
(:data:`edgeq.sim.shapes.SHAPES`: cube, long box, cylinder, triangular prism, half-cylinder,
hexagonal prism, slab), each scaled by 0.9-1.15, resting on the table or on a flat block top, at
random yaw (cylinders lie down and prisms stand up half of the time), in VPG's palette
(:data:`edgeq.sim.shapes.PALETTE`, jittered) or a random colour; half of the scenes are clustered
so blocks touch. The heightmap is the simulator's own exact orthographic render
(:func:`edgeq.sim.raster.rasterize_heightmap`): VPG's cells (224 x 224 at 2 mm, rows y, columns
x, the VPG workspace), empty cells the table (:data:`edgeq.sim.raster.TABLE_RGB`, its brightness
jittered a little per scene). So calibration data looks like what the policy sees in the
simulator, and the shapes and colours are defined once.

Scene ``i`` of seed ``s`` is a pure function of ``(s, i)``: :class:`SynthSource` renders any item
on demand in any order, the same on every machine. Torch-free and pybullet-free, numpy only.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from ..sim.raster import TABLE_RGB, Body, quat_to_matrix, rasterize_heightmap
from ..sim.shapes import PALETTE, SHAPES, Shape
from .source import Heightmap, HeightmapSource

MAX_OBJECTS = 12
#: Shapes that also appear turned 90 degrees about their long axis: a cylinder lying on its
#: side, a triangular prism standing on its end.
TIPPABLE = ("cylinder", "triangular_prism")

Workspace = Sequence[Sequence[float]]


def scaled(shape: Shape, s: float) -> Shape:
    """``shape`` with every length multiplied by ``s`` (its faces recomputed)."""
    return dataclasses.replace(
        shape, polygon=tuple((u * s, v * s) for u, v in shape.polygon), length=shape.length * s
    )


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> Tuple[float, float, float, float]:
    """Hamilton product of two (x, y, z, w) quaternions: rotation ``b`` then ``a``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def random_block(rng: np.random.Generator) -> Tuple[Shape, Tuple[float, float, float, float], float, float]:
    """(shape, orientation quaternion xyzw, centroid height above its support, footprint radius)."""
    name = sorted(SHAPES)[int(rng.integers(len(SHAPES)))]
    shape = scaled(SHAPES[name], float(rng.uniform(0.9, 1.15)))
    quat = (0.0, 0.0, 0.0, 1.0)
    if name in TIPPABLE and rng.random() < 0.5:
        quat = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # 90 degrees about x
    yaw = float(rng.uniform(0, math.pi))
    quat = _quat_mul((0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)), quat)
    verts = shape.vertices @ quat_to_matrix(quat).T
    return shape, quat, float(-verts[:, 2].min()), float(np.hypot(verts[:, 0], verts[:, 1]).max())


def _colour(rng: np.random.Generator) -> Tuple[int, int, int]:
    if rng.random() < 0.75:
        base = np.array(PALETTE[int(rng.integers(len(PALETTE)))], dtype=np.float64) * 255.0
        rgb = np.clip(base + rng.uniform(-18, 18, 3), 0, 255)
    else:
        rgb = rng.uniform(20, 255, 3)
    return tuple(int(v) for v in np.rint(rgb))  # type: ignore[return-value]


def _window(
    x0: float, y0: float, radius: float, workspace: Workspace, resolution: float, size: Tuple[int, int]
) -> Tuple[int, int, int, int]:
    """Cells (r0, r1, c0, c1), end exclusive, whose centres may lie under a disc of ``radius``."""
    (xmin, _), (ymin, _), _ = workspace
    c0 = max(int(math.floor((x0 - radius - xmin) / resolution)), 0)
    c1 = min(int(math.ceil((x0 + radius - xmin) / resolution)) + 1, size[1])
    r0 = max(int(math.floor((y0 - radius - ymin) / resolution)), 0)
    r1 = min(int(math.ceil((y0 + radius - ymin) / resolution)) + 1, size[0])
    return r0, r1, c0, c1


def scene_bodies(
    rng: np.random.Generator,
    num_objects: Optional[int] = None,
    size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
    resolution: float = DEFAULT_RESOLUTION,
    workspace: Workspace = DEFAULT_WORKSPACE,
) -> List[Body]:
    """The posed blocks of one random tabletop: (shape, centroid xyz, quaternion xyzw, rgb) each.

    Blocks are placed one after another (up to 30 tries each); one that would overlap another
    is moved elsewhere, or, now and then, stacked on a flat, fully supporting block top.
    """
    (xmin, xmax), (ymin, ymax), zlim = workspace
    # Place blocks where the heightmap sees them: a heightmap smaller than the workspace covers
    # only its first size * resolution metres (rows are y, columns are x).
    xmax, ymax = min(xmax, xmin + size[1] * resolution), min(ymax, ymin + size[0] * resolution)
    depth = np.zeros(size)  # heights so far, for the overlap test
    n = int(num_objects if num_objects is not None else rng.integers(1, MAX_OBJECTS + 1))
    clustered = rng.random() < 0.5
    margin = 0.04
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    centres = [
        (cx + rng.uniform(-0.08, 0.08), cy + rng.uniform(-0.08, 0.08)) for _ in range(int(rng.integers(1, 4)))
    ]
    bodies: List[Body] = []
    for _ in range(n):
        shape, quat, rest_z, radius = random_block(rng)
        rgb = _colour(rng)
        for _try in range(30):
            if clustered:
                ox, oy = centres[int(rng.integers(len(centres)))]
                x0, y0 = ox + rng.normal(0, 0.03), oy + rng.normal(0, 0.03)
            else:
                x0, y0 = rng.uniform(xmin + margin, xmax - margin), rng.uniform(ymin + margin, ymax - margin)
            if not (xmin + radius <= x0 <= xmax - radius and ymin + radius <= y0 <= ymax - radius):
                continue
            r0, r1, c0, c1 = _window(x0, y0, radius, workspace, resolution, size)
            if r1 <= r0 or c1 <= c0:
                continue
            window = (
                (xmin + c0 * resolution, xmin + c1 * resolution),
                (ymin + r0 * resolution, ymin + r1 * resolution),
                zlim,
            )
            _, alone = rasterize_heightmap(
                [(shape, (x0, y0, rest_z), quat, rgb)], window, resolution, (r1 - r0, c1 - c0)
            )
            inside = alone > 0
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
            region = depth[r0:r1, c0:c1]
            np.maximum(region, np.where(inside, alone + base, 0.0), out=region)
            bodies.append((shape, (float(x0), float(y0), base + rest_z), quat, rgb))
            break
    return bodies


def render_scene(
    rng: np.random.Generator,
    num_objects: Optional[int] = None,
    size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
    resolution: float = DEFAULT_RESOLUTION,
    workspace: Workspace = DEFAULT_WORKSPACE,
) -> Heightmap:
    """One random tabletop: color uint8 (H, W, 3) RGB and depth float32 (H, W) metres."""
    size = (int(size[0]), int(size[1]))
    table = np.clip(np.array(TABLE_RGB, dtype=np.float64) + rng.uniform(-8, 8), 0, 255)
    bodies = scene_bodies(rng, num_objects, size, resolution, workspace)
    color, depth = rasterize_heightmap(bodies, workspace, resolution, size)
    color[depth == 0] = np.rint(table).astype(np.uint8)
    return color, depth


class SynthSource(HeightmapSource):
    """``count`` synthetic tabletops of ``seed``; item ``i`` is rendered on demand from ``(seed, i)``."""

    def __init__(
        self,
        count: int,
        seed: int = 0,
        size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
        resolution: float = DEFAULT_RESOLUTION,
        workspace: Workspace = DEFAULT_WORKSPACE,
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


def write_synth(
    folder: Union[str, Path], n: int, seed: int = 0, fmt: str = "npz", progress: bool = False
) -> Path:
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
