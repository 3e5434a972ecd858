"""Packed scenes: random clusters of blocks placed side by side, touching (training clutter).

VPG's random drops (``SimEnv.reset``) seldom leave blocks pressed against each other, yet that is
where a grasp fails (a finger lands on the neighbour) and a push first pays off. A packed scene
puts the blocks in clusters (1 to 3, more when blocks are left over); a cluster is a grid of
1 x 2 up to 3 x 4 blocks side by side with gaps of at most ``MAX_GAP`` (well under a finger's
1 cm thickness), each row one shape laid lengthwise or turned a quarter, the cluster turned by a
random yaw and placed at a random spot, clear of the other clusters. The layouts are drawn, not
copied from the test scenarios.

edgeq's shapes stand in their natural pose (as in the shipped scenarios); a VPG mesh lies on
the side that makes it lowest (its longest axis flat, as in VPG's test cases).

``packed_layout`` returns the poses only (pure numpy, seeded), so a layout can be checked
without PyBullet; ``SimEnv.reset_packed`` builds and settles it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np

from .meshes import euler_matrix, geometry, is_mesh_name, matrix_to_euler

MAX_GAP = 0.002  # m between neighbouring blocks of a cluster (drawn in 0 .. MAX_GAP)
CLUSTER_CLEARANCE = 0.04  # m between the bounding rectangles of two clusters
GRIDS: Tuple[Tuple[int, int], ...] = ((1, 2), (1, 3), (1, 4), (2, 2), (2, 3), (3, 3), (2, 4), (3, 4))

Pose = Tuple[str, Tuple[float, float, float], Tuple[float, float, float]]


@dataclass(frozen=True)
class Area:
    """The rectangle the blocks of a packed scene lie inside: ``centre`` (x, y) +- ``half_size``."""

    centre: Tuple[float, float]
    half_size: Tuple[float, float]


def _rows_of(n: int, rng: np.random.Generator) -> Tuple[int, int]:
    """A grid of at most ``n`` blocks (rows, columns), drawn uniformly among those that fit."""
    fits = [g for g in GRIDS if g[0] * g[1] <= n]
    if not fits:
        return (1, n)
    return fits[int(rng.integers(len(fits)))]


@functools.lru_cache(maxsize=64)
def resting(shape: str) -> Tuple[float, float, float, np.ndarray]:
    """Footprint width (x), depth (y), rest height of the centre, and the base rotation."""
    geo = geometry(shape)
    if not is_mesh_name(shape):
        w, d, _ = geo.extent
        return w, d, geo.rest_z, np.eye(3)
    lowest = int(np.argmin(geo.extent))
    turn = {0: euler_matrix(0.0, math.pi / 2, 0.0), 1: euler_matrix(math.pi / 2, 0.0, 0.0), 2: np.eye(3)}[
        lowest
    ]
    v = geo.vertices @ turn.T
    span = v.max(axis=0) - v.min(axis=0)
    return float(span[0]), float(span[1]), float(-v[:, 2].min()), turn


def rest_orientation(shape: str, yaw: float) -> Tuple[float, float, float]:
    """Euler angles of ``shape`` resting, turned by ``yaw`` about world z, in the convention
    ``SimEnv.add_object`` reads for it (PyBullet's for edgeq shapes, V-REP's for meshes)."""
    if not is_mesh_name(shape):
        return (0.0, 0.0, yaw)
    return matrix_to_euler(euler_matrix(0.0, 0.0, yaw) @ resting(shape)[3])


Block = Tuple[str, float, float, float]  # shape, u, v, yaw within the cluster (0 or pi/2)


def footprint(shape: str, turned: float) -> Tuple[float, float]:
    """Size of ``shape`` along the cluster's u and v axes, turned by 0 or pi/2 within it."""
    w, d = resting(shape)[:2]
    return (d, w) if turned else (w, d)


def _cluster(
    shapes: Sequence[str], rows: int, cols: int, rng: np.random.Generator
) -> Tuple[List[Block], Tuple[float, float]]:
    """Blocks of one cluster in its own frame, and its half-sizes along u, v.

    Each row is one shape, lengthwise along the row or turned a quarter (side by side), drawn
    with equal odds: a long block is then touched on its ends or on its long sides."""
    row_shapes = [
        (shapes[int(rng.integers(len(shapes)))], float(rng.random() < 0.5) * math.pi / 2) for _ in range(rows)
    ]
    depths = [footprint(s, t)[1] for s, t in row_shapes]
    v, vs = 0.0, []
    for i, d in enumerate(depths):
        if i:
            v += (depths[i - 1] + d) / 2 + rng.uniform(0.0, MAX_GAP)
        vs.append(v)
    v_mid = (vs[0] + vs[-1]) / 2
    blocks: List[Block] = []
    for (shape, turned), v in zip(row_shapes, vs):
        width = footprint(shape, turned)[0]
        u, us = 0.0, []
        for j in range(cols):
            if j:
                u += width + rng.uniform(0.0, MAX_GAP)
            us.append(u)
        u_mid = (us[0] + us[-1]) / 2
        blocks += [(shape, uu - u_mid, v - v_mid, turned) for uu in us]
    hu = max(abs(u) + footprint(s, t)[0] / 2 for s, u, v, t in blocks)
    hv = max(abs(v) + footprint(s, t)[1] / 2 for s, u, v, t in blocks)
    return blocks, (hu, hv)


def _corners(x: float, y: float, yaw: float, half: Tuple[float, float]) -> np.ndarray:
    """The 4 corners (4, 2) of a rectangle of half-sizes ``half`` centred at (x, y), turned by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * half
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex quadrilaterals intersect (separating-axis test on their edge normals)."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def packed_layout(
    num_objects: int,
    shapes: Sequence[str],
    area: Area,
    rng: np.random.Generator,
    max_clusters: int = 3,
    tries: int = 40,
) -> List[Pose]:
    """Poses of up to ``num_objects`` blocks in touching clusters.

    ``1..max_clusters`` clusters share the blocks; blocks left over (a grid holds fewer than its
    share) form further clusters.
    Every block lies inside ``area``, and each cluster's bounding
    rectangle, grown by ``CLUSTER_CLEARANCE / 2``, overlaps no other. A cluster that finds no
    free spot in ``tries`` draws loses its last row or column and tries again, down to one loose
    block, so a crowded square yields fewer blocks rather than overlapping ones. Each block is in
    its resting pose (``resting``), its yaw its cluster's (plus a quarter turn for a row
    laid side by side).
    """
    if num_objects < 1:
        raise ValueError(f"num_objects {num_objects} must be >= 1")
    centre, half_size = area.centre, area.half_size
    left = num_objects
    n_clusters = int(rng.integers(1, max_clusters + 1))
    placed: List[np.ndarray] = []  # grown bounding rectangles
    poses: List[Pose] = []
    lo = np.array([centre[0] - half_size[0], centre[1] - half_size[1]])
    hi = np.array([centre[0] + half_size[0], centre[1] + half_size[1]])
    k = 0
    while left > 0 and k < n_clusters + num_objects:
        share = left if k >= n_clusters - 1 else max(2, int(round(left / (n_clusters - k))))
        rows, cols = _rows_of(min(share, left), rng)
        k += 1
        yaw = float(rng.uniform(0.0, math.pi))
        spot = None
        while spot is None and rows * cols >= 1:
            blocks, half = _cluster(shapes, rows, cols, rng)
            for _ in range(tries):
                x, y = rng.uniform(lo, hi)
                box = _corners(x, y, yaw, half)
                if (box < lo).any() or (box > hi).any():
                    continue
                grown = _corners(
                    x, y, yaw, (half[0] + CLUSTER_CLEARANCE / 2, half[1] + CLUSTER_CLEARANCE / 2)
                )
                if not any(_overlap(grown, other) for other in placed):
                    spot = (x, y)
                    break
            else:
                rows, cols = (rows - 1, cols) if rows > 1 and rows >= cols else (rows, cols - 1)
        if spot is None:
            continue
        x, y = spot
        placed.append(grown)
        c, s = math.cos(yaw), math.sin(yaw)
        for shape, u, v, turned in blocks:
            z = resting(shape)[2] + 1e-4
            poses.append(
                (shape, (x + c * u - s * v, y + s * u + c * v, z), rest_orientation(shape, yaw + turned))
            )
        left -= len(blocks)
    return poses
