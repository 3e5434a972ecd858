"""Camera frame -> orthographic RGB-D heightmap, as VPG's ``utils.get_heightmap`` builds it.

Scale the depth image by the camera's depth scale (VPG's main loop multiplies it by
``camera_depth_scale.txt`` before ``get_heightmap``; 1 in its simulator), back-project every depth
pixel with the pinhole intrinsics, move the points to the robot frame with the 4x4 camera pose,
keep those inside the workspace's x and y limits and below its z top, and bin them by (x, y) at
``resolution`` metres per cell, keeping the highest point of each cell (VPG sorts by z and writes
in order, so the last = highest point wins; done here explicitly). Rows are y, columns are x.
Depth is ``z - zmin`` with negatives set to 0; then, as VPG does, every cell whose value equals
``-zmin`` exactly is set to NaN, which VPG's main loop turns into 0: empty cells, and with VPG's
``zmin = -0.0001`` also a cell whose highest point lies exactly at z = 0.

A pixel with no reading is "no point here" and dropped: a depth that is not finite (ROS REP 117
for float images: +Inf beyond the sensor's range, -Inf too close, NaN no measurement), a depth of
0 or below (REP 117's "no return" of a 16UC1 image, RealSense's 0; nothing lies at a camera's
centre or behind it), and a pixel a ``numpy.ma`` mask hides (in the depth or the colour image).
VPG's ``get_heightmap`` drops the non-finite pixels too, but projects a 0 to the camera centre: a
phantom point at the camera's height whenever the camera sits inside the workspace below its z
top (harmless only while it sits above it); edgeq drops it.

No decision on nothing: a frame whose points fill fewer than :data:`~.bounds.MIN_FRAME_CELLS` of
the heightmap's cells is refused with :class:`EmptyFrame` (an :class:`EdgeqError`), one line
saying how many pixels had a reading, how many fell inside the workspace and how many cells they
filled. Checked first (:func:`check_camera`, for every caller: ``Runtime.step_camera``,
``ClosedLoop`` frames): a finite pinhole matrix without skew, last row ``0 0 1``; a proper rigid
pose (orthonormal within :data:`~.bounds.POSE_TOLERANCE`, determinant +1: a reflection would
mirror the heightmap, last row ``0 0 0 1``); at most :data:`~.bounds.MAX_FRAME_PIXELS` pixels;
the depth scale, workspace and resolution; depth in metres after the scale.
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import math
from typing import Any, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError
from .bounds import (
    AFFINE_TOLERANCE,
    MAX_CAMERA_DEPTH_M,
    MAX_DEPTH_SCALE,
    MAX_FRAME_PIXELS,
    MIN_FRAME_CELLS,
    POSE_TOLERANCE,
    finite,
)
from .spec import MAX_HEIGHTMAP_SIDE


class EmptyFrame(EdgeqError):
    """A camera frame that shows too little of the workspace to decide on (:data:`MIN_FRAME_CELLS`).

    A robot loop that expects blind frames (the arm in front of the camera) catches this one
    class and skips the frame; nothing is decided and nothing is executed."""


def heightmap_shape(workspace: Sequence[Sequence[float]], resolution: float) -> Tuple[int, int]:
    """(rows, cols) of the heightmap of ``workspace`` (VPG: round(extent / resolution))."""
    (x0, x1), (y0, y1) = workspace[0], workspace[1]
    return int(round((y1 - y0) / resolution)), int(round((x1 - x0) / resolution))


def min_cells(rows: int, cols: int) -> int:
    """The fewest heightmap cells a frame's points must fill (:data:`MIN_FRAME_CELLS`, at least 1)."""
    return max(1, math.ceil(MIN_FRAME_CELLS * rows * cols))


def _numbers(what: str, value: Any, shape: str) -> np.ndarray:
    if np.ma.isMaskedArray(value) and np.ma.getmaskarray(value).any():
        raise EdgeqError(f"{what} has masked entries; expected every number of the {shape} matrix")
    try:
        return np.asarray(np.ma.getdata(value), dtype=np.float64)
    except (TypeError, ValueError):
        raise EdgeqError(f"{what} must be a numeric {shape} array") from None


def check_camera(intrinsics: Any, camera_pose: Any) -> Tuple[np.ndarray, np.ndarray]:
    """Finite pinhole intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0 (no
    skew), and a finite proper rigid 4x4 camera-to-robot pose; returns them as float64 arrays."""
    k = _numbers("intrinsics", intrinsics, "3x3")
    t = _numbers("camera_pose", camera_pose, "4x4")
    expected = "expected a finite 3x3 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        shown = k.tolist() if k.size <= 9 else k.shape
        raise EdgeqError(f"intrinsics {shown} are not accepted; {expected} (pixels)")
    tol = AFFINE_TOLERANCE
    if abs(k[0, 1]) > tol * k[0, 0] or abs(k[1, 0]) > tol * k[0, 0]:
        raise EdgeqError(
            f"intrinsics skew {k[0, 1]:g} / K[1][0] {k[1, 0]:g} is not accepted; {expected}: the "
            "back-projection (VPG's) has no skew term"
        )
    if not np.allclose(k[2], (0.0, 0.0, 1.0), rtol=0, atol=tol):
        raise EdgeqError(f"intrinsics last row {k[2].tolist()} is not accepted; expected [0, 0, 1]")
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise EdgeqError(
            f"camera_pose {t.shape} is not accepted; expected a finite 4x4 camera-to-robot transform"
        )
    rot = t[:3, :3]
    off = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if off > POSE_TOLERANCE or not np.allclose(t[3], (0, 0, 0, 1), rtol=0, atol=tol):
        raise EdgeqError(
            f"camera_pose is not a rigid transform (R R^T differs from I by {off:.3g}, accepted "
            f"{POSE_TOLERANCE:g}; last row {t[3].tolist()}, expected 0 0 0 1)"
        )
    det = float(np.linalg.det(rot))
    if det <= 0:
        raise EdgeqError(
            f"camera_pose's rotation has determinant {det:.4g}: a reflection, which mirrors the "
            "heightmap; expected a proper rotation (determinant +1)"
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
    rows, cols = heightmap_shape(ws, res)
    if not (1 <= rows <= MAX_HEIGHTMAP_SIDE and 1 <= cols <= MAX_HEIGHTMAP_SIDE):
        raise EdgeqError(
            f"workspace {ws} at {res:g} m per cell gives a {rows:,} x {cols:,} heightmap; accepted: "
            f"1 .. {MAX_HEIGHTMAP_SIDE} cells a side"
        )
    return ws, res


def _depth_metres(depth: object, depth_scale: object) -> Tuple[np.ndarray, float]:
    """The depth image in metres (float64), NaN where a pixel has no reading; and the scale."""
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
    if depth.size > MAX_FRAME_PIXELS:
        raise EdgeqError(
            f"depth image {depth.shape[0]:,} x {depth.shape[1]:,} ({depth.size:,} pixels) is not "
            f"accepted; at most {MAX_FRAME_PIXELS:,} pixels (4096 x 4096)"
        )
    scale = finite(
        "depth_scale",
        depth_scale,
        0.0,
        MAX_DEPTH_SCALE,
        lo_open=True,
        unit="metres per depth unit (1 for metres, 0.001 for millimetres)",
    )
    raw = np.ma.getdata(depth)
    with np.errstate(invalid="ignore"):  # REP 117: +-Inf, NaN; 0: "no return"; < 0: behind the camera
        reading = np.isfinite(raw) & (raw > 0)
    if np.ma.isMaskedArray(depth):
        reading &= ~np.ma.getmaskarray(depth)
    top = float(raw[reading].max()) if reading.any() else 0.0
    if top * scale > MAX_CAMERA_DEPTH_M:  # a Python float: 1e306 * 1000 is inf, not an overflow warning
        raise EdgeqError(
            f"depth image max {top:.4g} x depth_scale {scale:g} = {top * scale:.4g} m is not accepted; "
            f"expected metres 0 .. {MAX_CAMERA_DEPTH_M:g} (give depth_scale 0.001 for a millimetre image)"
        )
    z = np.full(raw.shape, np.nan)
    z[reading] = raw[reading].astype(np.float64) * scale
    return z, scale


def _check(
    color: object, depth: object, intrinsics: object, pose: object, depth_scale: object = 1.0
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    z, _ = _depth_metres(depth, depth_scale)
    if not isinstance(color, np.ndarray) or color.shape != z.shape + (3,) or color.dtype != np.uint8:
        got = f"{color.dtype} {color.shape}" if isinstance(color, np.ndarray) else type(color).__name__
        raise EdgeqError(f"color image {got} is not accepted; expected uint8 RGB {z.shape + (3,)}")
    if np.ma.isMaskedArray(color):  # a pixel whose colour is hidden has no reading either
        hidden = np.ma.getmaskarray(color).any(axis=2)
        z[hidden] = np.nan
        color = np.ma.getdata(color)
    k, t = check_camera(intrinsics, pose)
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
    image is in metres, 0.001 for a millimetre ``uint16`` image). Raises :class:`EmptyFrame` when
    the frame's points fill fewer than :func:`min_cells` cells.
    """
    color, z, k, pose = _check(color, depth, intrinsics, camera_pose, depth_scale)
    ((x0, x1), (y0, y1), (z0, z1)), resolution = _check_grid(workspace, resolution)
    rows, cols = heightmap_shape(workspace, resolution)
    h, w = z.shape
    idx = np.flatnonzero(~np.isnan(z))  # the pixels with a reading, row-major
    zc = z.ravel()[idx]
    px, py = (idx % w).astype(np.float64), (idx // w).astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # a far point may overflow: inf, dropped below
        cam = np.stack([(px - k[0, 2]) * zc / k[0, 0], (py - k[1, 2]) * zc / k[1, 1], zc])
        pts = pose[:3, :3] @ cam + pose[:3, 3:4]  # (3, N) robot frame
        keep = (pts[0] >= x0) & (pts[0] < x1) & (pts[1] >= y0) & (pts[1] < y1) & (pts[2] < z1)
    rgb = color.reshape(-1, 3)[idx[keep]]
    pts = pts[:, keep]
    c = np.floor((pts[0] - x0) / resolution).astype(np.int64)
    r = np.floor((pts[1] - y0) / resolution).astype(np.int64)
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)  # float edge cases at x1 / y1
    r, c, zs, rgb = r[inside], c[inside], pts[2, inside], rgb[inside]
    cell = r * cols + c
    order = np.lexsort((-zs, cell))  # by cell, highest point first
    first = np.ones(order.size, dtype=bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    top = order[first]
    need = min_cells(rows, cols)
    if top.size < need:
        raise EmptyFrame(
            f"camera frame: {zc.size:,} of {h * w:,} depth pixels have a reading, {zs.size:,} fall inside "
            f"the workspace, filling {top.size:,} of {rows * cols:,} heightmap cells; accepted: at least "
            f"{need:,} ({MIN_FRAME_CELLS:.0%}); check the depth_scale, intrinsics and camera_pose "
            "(no decision is made on a frame that does not show the table)"
        )
    depth_hm = np.zeros(rows * cols, dtype=np.float64)  # VPG: zeros, minus zmin below
    color_hm = np.zeros((rows * cols, 3), dtype=np.uint8)
    depth_hm[cell[top]] = zs[top]
    color_hm[cell[top]] = rgb[top]
    depth_hm = depth_hm - z0
    depth_hm[depth_hm < 0] = 0.0
    depth_hm[depth_hm == -z0] = 0.0  # VPG: NaN (empty, or exactly at z = 0), 0 in its main loop
    return color_hm.reshape(rows, cols, 3), depth_hm.reshape(rows, cols).astype(np.float32)
