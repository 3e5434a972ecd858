"""Camera frame -> orthographic RGB-D heightmap, as VPG's ``utils.get_heightmap`` builds it.

Back-project every depth pixel with the pinhole intrinsics, move the points to the robot frame
with the 4x4 camera pose, keep those inside the workspace's x and y limits and below its z top,
and bin them by (x, y) at ``resolution`` metres per cell, keeping the highest point of each cell
(VPG sorts by z and writes in order, so the last = highest point wins; done here explicitly).
Rows are y, columns are x. Depth is ``z - zmin`` (negatives -> 0); empty cells and NaN are 0
(VPG marked them NaN and its main loop set them to 0). Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

from ..errors import EdgeqError


def heightmap_shape(workspace: Sequence[Sequence[float]], resolution: float) -> Tuple[int, int]:
    """(rows, cols) of the heightmap of ``workspace`` (VPG: round(extent / resolution))."""
    (x0, x1), (y0, y1) = workspace[0], workspace[1]
    return int(round((y1 - y0) / resolution)), int(round((x1 - x0) / resolution))


def _check(color: object, depth: object, intrinsics: object, pose: object) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        got = f"{depth.dtype} {depth.shape}" if isinstance(depth, np.ndarray) else type(depth).__name__
        raise EdgeqError(f"depth image {got} is not accepted; expected a float (H, W) array in metres")
    if not isinstance(color, np.ndarray) or color.shape != depth.shape + (3,) or color.dtype != np.uint8:
        got = f"{color.dtype} {color.shape}" if isinstance(color, np.ndarray) else type(color).__name__
        raise EdgeqError(f"color image {got} is not accepted; expected uint8 RGB {depth.shape + (3,)}")
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape != (3, 3):
        raise EdgeqError(f"intrinsics shape {k.shape} is not accepted; expected the 3x3 pinhole matrix")
    t = np.asarray(pose, dtype=np.float64)
    if t.shape != (4, 4):
        raise EdgeqError(f"camera_pose shape {t.shape} is not accepted; expected a 4x4 camera-to-robot transform")
    return color, depth, k, t


def from_rgbd(
    color: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    camera_pose: np.ndarray,
    workspace: Sequence[Sequence[float]],
    resolution: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """(color heightmap uint8 (H, W, 3), depth heightmap float32 (H, W) metres above zmin)."""
    color, depth, k, pose = _check(color, depth, intrinsics, camera_pose)
    if resolution <= 0:
        raise EdgeqError(f"resolution {resolution} is not accepted; expected > 0 metres per cell")
    (x0, x1), (y0, y1), (z0, z1) = [tuple(float(v) for v in p) for p in workspace]
    rows, cols = heightmap_shape(workspace, resolution)
    h, w = depth.shape
    px, py = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth.astype(np.float64).ravel()
    cam = np.stack([(px.ravel() - k[0, 2]) * z / k[0, 0], (py.ravel() - k[1, 2]) * z / k[1, 1], z])
    pts = pose[:3, :3] @ cam + pose[:3, 3:4]  # (3, N) robot frame
    with np.errstate(invalid="ignore"):  # NaN depth gives NaN points: every comparison drops them
        keep = (pts[0] >= x0) & (pts[0] < x1) & (pts[1] >= y0) & (pts[1] < y1) & (pts[2] < z1)
    pts = pts[:, keep]
    rgb = color.reshape(-1, 3)[keep]
    c = np.floor((pts[0] - x0) / resolution).astype(np.int64)
    r = np.floor((pts[1] - y0) / resolution).astype(np.int64)
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)  # float edge cases at x1 / y1
    r, c, zs, rgb = r[inside], c[inside], pts[2, inside], rgb[inside]
    cell = r * cols + c
    order = np.lexsort((-zs, cell))  # by cell, highest point first
    first = np.ones(order.size, dtype=bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    top = order[first]
    depth_hm = np.zeros(rows * cols, dtype=np.float64)
    color_hm = np.zeros((rows * cols, 3), dtype=np.uint8)
    depth_hm[cell[top]] = np.maximum(zs[top] - z0, 0.0)
    color_hm[cell[top]] = rgb[top]
    return color_hm.reshape(rows, cols, 3), depth_hm.reshape(rows, cols).astype(np.float32)
