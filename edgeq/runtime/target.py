"""Where an action goes on the table: the robot position of a chosen heightmap cell.

Torch-free, Python 3.8 compatible (numpy and OpenCV only). The one implementation of the rule,
used by the runtime (``Postprocessor.action``, hence ``Action.position`` and the closed loop's
targets) and by the simulator (``SimEnv.push`` takes its safe z from here; ``SimEnv.execute``
goes where ``Action.position`` says).

The network's argmax can only sit on its coarse 20 x 20 output grid (3.36 cm apart on VPG's
workspace, ``docs/closed_loop.md``), while the heightmap resolves the scene at 2 mm. So:

- **Grasp**: the target is the centre of the object under the chosen cell, when the open jaws
  can take that object there. The object is the 4-connected region of heightmap cells higher
  than ``OBJECT_HEIGHT`` that holds the chosen cell (or, if the cell is on the table, the
  nearest object cell within the chosen sample's bilinear support: one coarse cell each way);
  the target is the mean of its cells' centres, z the height there. It is taken only if
  (1) the region ends within ``MAX_OPENING`` of the cell and its centre lies on it and within one
  coarse cell of the cell (clutter merged into one region fails these), (2) it is no wider than
  ``MAX_OPENING`` along the jaw's closing axis, and (3) the fingers' path is clear: no cell of
  another object in the band the open fingers land in and close through (``MAX_OPENING / 2 +
  FINGER_THICKNESS`` each way along the closing axis, ``FINGER_WIDTH / 2`` across it). Otherwise
  (an object pressed between others, nothing near) the target is the chosen cell itself: there
  the network's own estimate of where a grasp works is all there is.
- **Push**: VPG's start point, the chosen cell, is kept (a push starts beside an object, not on
  it); z is VPG's safe z: the highest surface within ``PUSH_WINDOW`` of the cell.

**VPG's rule on request** (``position="vpg"``, :func:`vpg_position`): the position VPG's
``main.py`` computes and hands to ``robot.grasp`` / ``robot.push`` (its ``primitive_position``):
``x = col * res + xmin``, ``y = row * res + ymin`` (the cell's corner, not its centre),
``z = depth[row, col] + zmin``; for a push z is the safe z above. What VPG's robot.py then does
with it is that robot's motion, not the decision, and stays the robot's: ``robot.grasp`` lowers z
to ``max(z - 0.04, zmin + 0.02)`` in VPG's simulator (``max(z - 0.05, zmin)`` on the UR5),
``robot.push`` raises it by 2.6 cm to the fingertip in the simulator (``max(z + 0.005, zmin +
0.005)`` on the UR5).

Positions of the default rule (``position="object"``) are cell centres: a heightmap cell
``(row, col)`` holds the points with
``floor((x - xmin) / res) = col`` (VPG's ``get_heightmap``, edgeq's rasterizer), so its centre is
``x = (col + 0.5) * res + xmin``, ``y = (row + 0.5) * res + ymin``; z is ``height + zmin``.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from ..errors import EdgeqError

OBJECT_HEIGHT = 0.01  # m: a cell higher than this is part of an object (the lowest block is 1.8 cm)
MAX_OPENING = 0.09  # m: the parallel jaw's largest opening (edgeq's simulated gripper)
FINGER_WIDTH = 0.02  # m: across the closing axis (edgeq's gripper)
FINGER_THICKNESS = 0.01  # m: along the closing axis
PUSH_WINDOW = FINGER_WIDTH / 2  # m: VPG's safe-z half-window (round(0.01 / res) cells)

Position = Tuple[float, float, float]

#: the rules for where an action goes: edgeq's (the default) and VPG's own (module docstring)
POSITION_RULES = ("object", "vpg")


def coarse_spacing(pad_size: int, output_size: int, align_corners: bool) -> float:
    """Heightmap cells between two samples of the coarse output once upsampled (16.8 for 320 / 20)."""
    return (pad_size - 1) / (output_size - 1) if align_corners else pad_size / output_size


def cell_centre(
    row: float, col: float, workspace: Sequence[Sequence[float]], resolution: float
) -> Tuple[float, float]:
    """Robot-frame (x, y) of the centre of heightmap cell ``(row, col)`` (fractional allowed)."""
    return (
        float(workspace[0][0] + (col + 0.5) * resolution),
        float(workspace[1][0] + (row + 0.5) * resolution),
    )


def push_height(
    depth: np.ndarray, row: int, col: int, resolution: float, half_width: float = PUSH_WINDOW
) -> float:
    """VPG's safe z of a push at cell ``(row, col)``: the highest height within ``half_width``
    (``round(half_width / res)`` cells each way, clipped to the map; 0 outside it)."""
    k = int(round(half_width / resolution))
    h, w = depth.shape
    win = depth[max(row - k, 0) : min(row + k + 1, h), max(col - k, 0) : min(col + k + 1, w)]
    return float(win.max()) if win.size else 0.0


def object_centre(
    depth: np.ndarray,
    row: int,
    col: int,
    angle_deg: float,
    resolution: float,
    cell_px: float,
    object_height: float = OBJECT_HEIGHT,
) -> Optional[Tuple[float, float]]:
    """Fractional ``(row, col)`` of the centre of the object under cell ``(row, col)``, or None.

    ``cell_px`` is the coarse output spacing in heightmap cells (``(P - 1) / (o - 1)`` = 16.8
    for VPG's 320 / 20); ``angle_deg`` the jaw's closing axis ((cos, sin) in (x, y) = (col, row)).
    None: no object cell near, or not one object the open jaws can take there (module docstring).
    """
    h, w = depth.shape
    reach = int(math.ceil(MAX_OPENING / resolution))
    r0, r1, c0, c1 = (
        max(row - reach, 0),
        min(row + reach + 1, h),
        max(col - reach, 0),
        min(col + reach + 1, w),
    )
    mask = np.ascontiguousarray(depth[r0:r1, c0:c1] > object_height)
    sr, sc = row - r0, col - c0
    k = int(math.floor(cell_px))  # the chosen sample's bilinear support: one coarse cell each way
    if not mask[sr, sc]:
        a0, b0 = max(sr - k, 0), max(sc - k, 0)
        rr, cc = np.nonzero(mask[a0 : sr + k + 1, b0 : sc + k + 1])
        if rr.size == 0:
            return None
        i = int(np.argmin((rr + a0 - sr) ** 2 + (cc + b0 - sc) ** 2))  # the nearest object cell
        sr, sc = int(rr[i]) + a0, int(cc[i]) + b0
    _, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=4)
    region = labels == labels[sr, sc]
    rr, cc = np.nonzero(region)
    # (1) cut off by the window (not by the map's edge): larger than one object the jaws reach
    if (
        (rr.min() == 0 and r0 > 0)
        or (rr.max() == mask.shape[0] - 1 and r1 < h)
        or (cc.min() == 0 and c0 > 0)
        or (cc.max() == mask.shape[1] - 1 and c1 < w)
    ):
        return None
    fr, fc = float(rr.mean()), float(cc.mean())
    on_it = region[int(math.floor(fr + 0.5)), int(math.floor(fc + 0.5))]
    if not on_it or max(abs(fr - (row - r0)), abs(fc - (col - c0))) > cell_px:
        return None
    # (2) it fits between the open jaws
    a = math.radians(angle_deg)
    ca, sa = math.cos(a), math.sin(a)
    along = cc * ca + rr * sa
    if (along.max() - along.min() + 1.0) * resolution > MAX_OPENING:
        return None
    # (3) no other object in the band the fingers land in and close through
    hu = (MAX_OPENING / 2 + FINGER_THICKNESS) / resolution
    hv = FINGER_WIDTH / 2 / resolution
    fr, fc = fr + r0, fc + c0
    m = int(math.ceil(math.hypot(hu, hv)))
    b0r, b1r, b0c, b1c = (
        max(int(fr) - m, 0),
        min(int(fr) + m + 2, h),
        max(int(fc) - m, 0),
        min(int(fc) + m + 2, w),
    )
    gr, gc = np.mgrid[b0r:b1r, b0c:b1c]
    du, dv = (gc - fc) * ca + (gr - fr) * sa, -(gc - fc) * sa + (gr - fr) * ca
    band = (np.abs(du) <= hu) & (np.abs(dv) <= hv) & (depth[b0r:b1r, b0c:b1c] > object_height)
    mine = np.zeros(band.shape, dtype=bool)
    wr0, wr1, wc0, wc1 = max(b0r, r0), min(b1r, r1), max(b0c, c0), min(b1c, c1)
    mine[wr0 - b0r : wr1 - b0r, wc0 - b0c : wc1 - b0c] = region[wr0 - r0 : wr1 - r0, wc0 - c0 : wc1 - c0]
    if np.any(band & ~mine):
        return None
    return fr, fc


def action_position(
    primitive: str,
    row: int,
    col: int,
    angle_deg: float,
    depth: np.ndarray,
    workspace: Sequence[Sequence[float]],
    resolution: float,
    cell_px: float,
) -> Position:
    """Robot-frame (x, y, z) of a ``primitive`` chosen at cell ``(row, col)`` (module docstring)."""
    zmin = float(workspace[2][0])
    if primitive == "push":
        x, y = cell_centre(row, col, workspace, resolution)
        return (x, y, push_height(depth, row, col, resolution) + zmin)
    centre = object_centre(depth, row, col, angle_deg, resolution, cell_px)
    if centre is None:
        x, y = cell_centre(row, col, workspace, resolution)
        return (x, y, float(depth[row, col]) + zmin)
    fr, fc = centre
    x, y = cell_centre(fr, fc, workspace, resolution)
    hr = min(max(int(math.floor(fr + 0.5)), 0), depth.shape[0] - 1)
    hc = min(max(int(math.floor(fc + 0.5)), 0), depth.shape[1] - 1)
    return (x, y, float(depth[hr, hc]) + zmin)


def vpg_position(
    primitive: str,
    row: int,
    col: int,
    depth: np.ndarray,
    workspace: Sequence[Sequence[float]],
    resolution: float,
) -> Position:
    """VPG's ``primitive_position`` of a ``primitive`` at cell ``(row, col)`` (main.py): the cell's
    corner ``(col * res + xmin, row * res + ymin)``, z the height there plus zmin; a push's z is
    VPG's safe z (the highest height within 1 cm, :func:`push_height`) plus zmin."""
    x = float(col * resolution + workspace[0][0])
    y = float(row * resolution + workspace[1][0])
    zmin = float(workspace[2][0])
    if primitive == "push":
        return (x, y, push_height(depth, row, col, resolution) + zmin)
    return (x, y, float(depth[row, col]) + zmin)


def check_position_rule(rule: object) -> str:
    """``rule`` if it names a position rule (:data:`POSITION_RULES`), else a one-line EdgeqError."""
    if not isinstance(rule, str) or rule not in POSITION_RULES:
        raise EdgeqError(
            f"position {rule!r} is not accepted; expected one of: {', '.join(POSITION_RULES)} "
            "(object: edgeq's rule, the object's centre for a grasp; vpg: VPG's primitive_position)"
        )
    return rule


def position_by_rule(
    rule: str,
    primitive: str,
    row: int,
    col: int,
    angle_deg: float,
    depth: np.ndarray,
    workspace: Sequence[Sequence[float]],
    resolution: float,
    cell_px: float,
) -> Position:
    """Robot-frame (x, y, z) of an action by ``rule``: ``"object"`` :func:`action_position`, ``"vpg"``
    :func:`vpg_position`."""
    if check_position_rule(rule) == "vpg":
        return vpg_position(primitive, row, col, depth, workspace, resolution)
    return action_position(primitive, row, col, angle_deg, depth, workspace, resolution, cell_px)
