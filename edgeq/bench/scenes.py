"""Realistic tabletop heightmaps for benchmarks and tests: blocks on a grey table.

Each scene drops 1..12 boxes and cylinders (VPG's block sizes: 2.5-5 cm sides, 2.5-10 cm tall,
stacked where they overlap) at random poses in the workspace centre, with VPG-like saturated
colours, the table at 0 m and a little sensor noise. Rendered exactly per cell centre, rows are
y and columns are x, like :func:`edgeq.heightmap.from_rgbd`. Torch-free, deterministic per seed.
"""

from __future__ import annotations

from typing import Iterator, List, Tuple

import numpy as np

from ..spec import ModelSpec

TABLE_RGB = (64, 64, 64)
COLORS = ((78, 121, 167), (89, 161, 79), (156, 117, 95), (242, 142, 43), (237, 201, 72),
          (186, 176, 172), (255, 87, 89), (176, 122, 161), (118, 183, 178), (255, 157, 167))


def tabletop_scene(spec: ModelSpec, rng: np.random.Generator, max_blocks: int = 12) -> Tuple[np.ndarray, np.ndarray]:
    """One (color uint8 (H,W,3), depth float32 (H,W)) heightmap of a random block scene."""
    h, w = spec.heightmap_size
    res = spec.resolution
    ys = (np.arange(h) + 0.5) * res  # cell centres, metres from the workspace corner
    xs = (np.arange(w) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    depth = np.zeros((h, w), dtype=np.float64)
    color = np.empty((h, w, 3), dtype=np.uint8)
    color[...] = TABLE_RGB
    cx, cy = w * res / 2, h * res / 2
    for _ in range(int(rng.integers(1, max_blocks + 1))):
        px = cx + rng.uniform(-0.35, 0.35) * w * res
        py = cy + rng.uniform(-0.35, 0.35) * h * res
        a, b = rng.uniform(0.025, 0.05, size=2)
        tall = rng.uniform(0.025, 0.1)
        yaw = rng.uniform(0, np.pi)
        dx, dy = gx - px, gy - py
        if rng.random() < 0.25:  # cylinder
            inside = dx * dx + dy * dy <= (a / 2) ** 2
        else:
            u = dx * np.cos(yaw) + dy * np.sin(yaw)
            v = -dx * np.sin(yaw) + dy * np.cos(yaw)
            inside = (np.abs(u) <= a / 2) & (np.abs(v) <= b / 2)
        if not inside.any():
            continue
        top = depth[inside].max() + tall  # rests on whatever is below it
        depth[inside] = top
        color[inside] = COLORS[int(rng.integers(len(COLORS)))]
    depth += rng.normal(0.0, 0.0005, size=depth.shape) * (depth > 0)
    np.clip(depth, 0.0, None, out=depth)
    return color, depth.astype(np.float32)


def tabletop_scenes(spec: ModelSpec, n: int, seed: int = 0) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``n`` scenes, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    return [tabletop_scene(spec, rng) for _ in range(n)]


def iter_scenes(spec: ModelSpec, seed: int = 0) -> Iterator[Tuple[np.ndarray, np.ndarray]]:
    """An endless stream of scenes (calibration sources, soak tests)."""
    rng = np.random.default_rng(seed)
    while True:
        yield tabletop_scene(spec, rng)
