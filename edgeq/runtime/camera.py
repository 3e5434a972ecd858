"""Camera frame -> orthographic RGB-D heightmap, as VPG's ``utils.get_heightmap`` builds it.

Scale the depth image by the camera's depth scale (VPG's main loop multiplies it by
``camera_depth_scale.txt`` before ``get_heightmap``; 1 in its simulator), back-project every depth
pixel with the pinhole intrinsics, move the points to the robot frame with the 4x4 camera pose,
keep those inside the workspace's x and y limits and below its z top, and bin them by (x, y) at
``resolution`` metres per cell, keeping the highest point of each cell (VPG sorts by z and writes
in order, so the last = highest point wins; done here explicitly). Rows are y, columns are x.
Depth is ``z - zmin`` with negatives set to 0; then, as VPG does, every cell whose value equals
``-zmin`` exactly is set to NaN, which VPG's main loop turns into 0: empty cells, and with VPG's
``zmin = -0.0001`` also a cell whose highest point lies exactly at z = 0. Depth pixels that are
not finite are "no point here" and dropped, as ROS REP 117 defines them for float depth images
(+Inf: beyond the sensor's range, -Inf: too close, NaN: no measurement) and as VPG's
``get_heightmap`` drops them (their points are never inside the workspace). Intrinsics, pose,
depth scale, workspace and resolution are checked first (:func:`check_camera`), for every caller
(``Runtime.step_camera``, ``ClosedLoop``).
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from typing import Any, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError
from .bounds import MAX_CAMERA_DEPTH_M, MAX_DEPTH_SCALE, finite


def heightmap_shape(workspace: Sequence[Sequence[float]], resolution: float) -> Tuple[int, int]:
    """(rows, cols) of the heightmap of ``workspace`` (VPG: round(extent / resolution))."""
    (x0, x1), (y0, y1) = workspace[0], workspace[1]
    return int(round((y1 - y0) / resolution)), int(round((x1 - x0) / resolution))


def check_camera(intrinsics: Any, camera_pose: Any) -> Tuple[np.ndarray, np.ndarray]:
    """Finite pinhole intrinsics with fx, fy > 0, and a finite rigid 4x4 camera-to-robot pose;
    returns them as float64 arrays."""
    try:
        k = np.asarray(intrinsics, dtype=np.float64)
        t = np.asarray(camera_pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise EdgeqError("intrinsics and camera_pose must be numeric arrays (3x3 and 4x4)") from None
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise EdgeqError(
            f"intrinsics {k.tolist() if k.size <= 9 else k.shape} are not accepted; expected a finite 3x3 "
            "pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (pixels)"
        )
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise EdgeqError(
            f"camera_pose {t.shape} is not accepted; expected a finite 4x4 camera-to-robot transform"
        )
    rot = t[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3) or not np.allclose(t[3], (0, 0, 0, 1), atol=1e-6):
        raise EdgeqError(
            "camera_pose is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)"
        )
    return k, t


def _check_grid(workspace: Any, resolution: Any) -> Tuple[Tuple[Tuple[float, float], ...], float]:
    res = finite("resolution", resolution, 0.0, 1.0, lo_open=True, unit="metres per cell")
    try:
        ws = tuple((float(a), float(b)) for a, b in workspace)
    except (TypeError, ValueError):
        raise EdgeqError(
            f"workspace {workspace!r} is not accepted; expected 3 pairs (min, max) of metres"
        ) from None
    if len(ws) != 3 or not all(np.isfinite(v).all() and v[0] < v[1] for v in ws):
        raise EdgeqError(
            f"workspace {workspace!r} is not accepted; expected 3 finite (min, max) pairs with min < max"
        )
    return ws, res


def _check(
    color: object, depth: object, intrinsics: object, pose: object, depth_scale: object = 1.0
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if (
        not isinstance(depth, np.ndarray)
        or depth.ndim != 2
        or not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.unsignedinteger))
    ):
        got = f"{depth.dtype} {depth.shape}" if isinstance(depth, np.ndarray) else type(depth).__name__
        raise EdgeqError(
            f"depth image {got} is not accepted; expected a float (H, W) array in metres "
            "(or unsigned integer camera units with their depth_scale)"
        )
    if not isinstance(color, np.ndarray) or color.shape != depth.shape + (3,) or color.dtype != np.uint8:
        got = f"{color.dtype} {color.shape}" if isinstance(color, np.ndarray) else type(color).__name__
        raise EdgeqError(f"color image {got} is not accepted; expected uint8 RGB {depth.shape + (3,)}")
    k, t = check_camera(intrinsics, pose)
    scale = finite(
        "depth_scale",
        depth_scale,
        0.0,
        MAX_DEPTH_SCALE,
        lo_open=True,
        unit="metres per depth unit (1 for metres, 0.001 for millimetres)",
    )
    z = depth.astype(np.float64) * scale
    z[~np.isfinite(z)] = np.nan  # REP 117: +-Inf and NaN mark "no point here"; NaN drops the point below
    top = float(np.nanmax(z)) if z.size and not np.isnan(z).all() else 0.0
    if top > MAX_CAMERA_DEPTH_M:
        raise EdgeqError(
            f"depth image max {top:.4g} m (depth_scale {scale:g}) is not accepted; expected metres "
            f"0 .. {MAX_CAMERA_DEPTH_M:g} (give depth_scale 0.001 for a millimetre image)"
        )
    return color, z, k, t


def from_rgbd(
    color: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    camera_pose: np.ndarray,
    workspace: Sequence[Sequence[float]],
    resolution: float,
    depth_scale: float = 1.0,
) -> Tuple[np.ndarray, np.ndarray]:
    """(color heightmap uint8 (H, W, 3), depth heightmap float32 (H, W) metres above zmin).

    ``depth_scale``: metres per unit of ``depth`` (VPG's ``camera_depth_scale.txt``; 1 when the
    image is in metres, 0.001 for a millimetre ``uint16`` image).
    """
    color, z, k, pose = _check(color, depth, intrinsics, camera_pose, depth_scale)
    ((x0, x1), (y0, y1), (z0, z1)), resolution = _check_grid(workspace, resolution)
    rows, cols = heightmap_shape(workspace, resolution)
    h, w = z.shape
    px, py = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = z.ravel()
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
    depth_hm = np.zeros(rows * cols, dtype=np.float64)  # VPG: zeros, minus zmin below
    color_hm = np.zeros((rows * cols, 3), dtype=np.uint8)
    depth_hm[cell[top]] = zs[top]
    color_hm[cell[top]] = rgb[top]
    depth_hm = depth_hm - z0
    depth_hm[depth_hm < 0] = 0.0
    depth_hm[depth_hm == -z0] = 0.0  # VPG: NaN (empty, or exactly at z = 0), 0 in its main loop
    return color_hm.reshape(rows, cols, 3), depth_hm.reshape(rows, cols).astype(np.float32)
