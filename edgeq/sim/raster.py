"""Exact orthographic RGB-D heightmaps from known block poses, and VPG's change test.

A heightmap cell (row r, col c) covers x in [xmin + c*res, xmin + (c+1)*res) and y likewise for
rows (VPG utils.get_heightmap: rows are y, columns are x). Its value is the highest point of any
block over the cell's centre, in metres above the table (z = 0); empty cells are 0 and show
:data:`TABLE_RGB`. Each block is a convex polytope ``n . p <= d``; the vertical line through a
cell centre meets it in the interval [max of lower bounds, min of upper bounds], so the top is
exact with no ray casting (docs/design.md §9: ~3 ms, and no 16384-ray limit to trip over).
Torch-free and pybullet-free: plain numpy on poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence, Tuple

import numpy as np

from ..runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from .shapes import Shape

#: Colour of empty table cells in the colour heightmap (RGB).
TABLE_RGB: Tuple[int, int, int] = (64, 64, 64)
#: VPG's push-change test: a push "changed" the scene when more than CHANGE_PIXELS cells moved
#: by more than CHANGE_MIN_M and at most CHANGE_MAX_M metres.
CHANGE_PIXELS = 300
CHANGE_MIN_M = 0.01
CHANGE_MAX_M = 0.3

Body = Tuple[Shape, Sequence[float], Sequence[float], Sequence[int]]  # shape, xyz, quat xyzw, rgb


@dataclass(frozen=True)
class _Canvas:
    """The heightmaps being drawn: ``color`` (H, W, 3) and ``depth`` (H, W), raised in place; cell
    (0, 0)'s corner at ``origin`` (x, y), ``resolution`` metres per cell, heights capped at ``zcap``."""

    color: np.ndarray
    depth: np.ndarray
    origin: Tuple[float, float]
    resolution: float
    zcap: float


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (x, y, z, w), PyBullet's order."""
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rasterize_heightmap(
    bodies: Iterable[Body],
    workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE,
    resolution: float = DEFAULT_RESOLUTION,
    size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
) -> Tuple[np.ndarray, np.ndarray]:
    """Colour (H, W, 3) uint8 RGB and depth (H, W) float32 heightmaps of posed convex bodies."""
    (xmin, _), (ymin, _), (zmin, zmax) = workspace
    rows, cols = size
    color = np.empty((rows, cols, 3), dtype=np.uint8)
    color[:] = TABLE_RGB
    depth = np.zeros((rows, cols), dtype=np.float64)
    zcap = zmax - zmin
    for shape, pos, quat, rgb in bodies:
        rot = quat_to_matrix(quat)
        p = np.asarray(pos, dtype=np.float64)
        verts = shape.vertices @ rot.T + p
        if getattr(shape, "triangles", None) is not None:  # a mesh: its own triangles, not a hull
            canvas = _Canvas(color, depth, (xmin, ymin), resolution, zcap)
            _raster_triangles(verts[shape.triangles], rgb, canvas)
            continue
        c0 = max(int(math.ceil((verts[:, 0].min() - xmin) / resolution - 0.5)), 0)
        c1 = min(int(math.floor((verts[:, 0].max() - xmin) / resolution - 0.5)), cols - 1)
        r0 = max(int(math.ceil((verts[:, 1].min() - ymin) / resolution - 0.5)), 0)
        r1 = min(int(math.floor((verts[:, 1].max() - ymin) / resolution - 0.5)), rows - 1)
        if c1 < c0 or r1 < r0 or verts[:, 2].max() <= 0.0:
            continue
        xs = xmin + (np.arange(c0, c1 + 1) + 0.5) * resolution
        ys = ymin + (np.arange(r0, r1 + 1) + 0.5) * resolution
        n = shape.normals @ rot.T  # (F, 3) world-frame outward normals
        d = shape.offsets + n @ p
        # slack s: the face constraint reads n_z * z <= s at this column.
        s = (
            d[:, None, None]
            - n[:, 0, None, None] * xs[None, None, :]
            - n[:, 1, None, None] * ys[None, :, None]
        )
        nz = n[:, 2]
        up, low, vert = nz > 1e-9, nz < -1e-9, np.abs(nz) <= 1e-9
        top = (s[up] / nz[up, None, None]).min(axis=0)
        bottom = (s[low] / nz[low, None, None]).max(axis=0) if low.any() else np.full_like(top, -np.inf)
        inside = top >= bottom
        if vert.any():
            inside &= (s[vert] >= -1e-12).all(axis=0)
        height = np.minimum(top, zcap)
        region = depth[r0 : r1 + 1, c0 : c1 + 1]
        higher = inside & (height > region) & (height > 0.0)
        region[higher] = height[higher]
        color[r0 : r1 + 1, c0 : c1 + 1][higher] = np.asarray(rgb, dtype=np.uint8)
    return color, depth.astype(np.float32)


def _raster_triangles(tri: np.ndarray, rgb: Sequence[int], canvas: _Canvas) -> None:
    """Raise the canvas's depth to the highest triangle of ``tri`` (T, 3, 3) over each cell centre.

    Cell centres on a triangle's edge count as inside (closed triangles, as the half-space test
    of convex bodies); vertical triangles are skipped, their neighbours give the same heights.
    """
    color, depth, origin = canvas.color, canvas.depth, canvas.origin
    resolution, zcap = canvas.resolution, canvas.zcap
    rows, cols = depth.shape
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    c0 = max(int(math.ceil((lo[0] - origin[0]) / resolution - 0.5)), 0)
    c1 = min(int(math.floor((hi[0] - origin[0]) / resolution - 0.5)), cols - 1)
    r0 = max(int(math.ceil((lo[1] - origin[1]) / resolution - 0.5)), 0)
    r1 = min(int(math.floor((hi[1] - origin[1]) / resolution - 0.5)), rows - 1)
    if c1 < c0 or r1 < r0 or hi[2] <= 0.0:
        return
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(area) > 1e-14
    a, b, c, area = a[keep], b[keep], c[keep], area[keep]
    xs = origin[0] + (np.arange(c0, c1 + 1) + 0.5) * resolution
    ys = origin[1] + (np.arange(r0, r1 + 1) + 0.5) * resolution
    X, Y = xs[None, None, :], ys[None, :, None]

    def edge(p: np.ndarray, q: np.ndarray) -> np.ndarray:  # signed area of (p, q, cell) / area
        return (
            (q[:, 0] - p[:, 0])[:, None, None] * (Y - p[:, 1, None, None])
            - (q[:, 1] - p[:, 1])[:, None, None] * (X - p[:, 0, None, None])
        ) / area[:, None, None]

    wa, wb, wc = edge(b, c), edge(c, a), edge(a, b)
    tol = -1e-9
    inside = (wa >= tol) & (wb >= tol) & (wc >= tol)
    z = wa * a[:, 2, None, None] + wb * b[:, 2, None, None] + wc * c[:, 2, None, None]
    top = np.where(inside, z, -np.inf).max(axis=0)
    height = np.minimum(top, zcap)
    region = depth[r0 : r1 + 1, c0 : c1 + 1]
    higher = (height > region) & (height > 0.0)
    region[higher] = height[higher]
    color[r0 : r1 + 1, c0 : c1 + 1][higher] = np.asarray(rgb, dtype=np.uint8)


def depth_changed(before: np.ndarray, after: np.ndarray, min_pixels: int = CHANGE_PIXELS) -> Tuple[bool, int]:
    """VPG's change test: (changed, number of cells with CHANGE_MIN_M < |dh| <= CHANGE_MAX_M)."""
    diff = np.abs(np.nan_to_num(after.astype(np.float64) - before.astype(np.float64)))
    count = int(np.count_nonzero((diff > CHANGE_MIN_M) & (diff <= CHANGE_MAX_M)))
    return count > min_pixels, count


def position_to_pixel(
    x: float,
    y: float,
    workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE,
    resolution: float = DEFAULT_RESOLUTION,
) -> Tuple[int, int]:
    """(row, col) of the cell holding robot-frame point (x, y); may lie outside the map."""
    return (
        int(math.floor((y - workspace[1][0]) / resolution)),
        int(math.floor((x - workspace[0][0]) / resolution)),
    )
