"""VPG's own position rule (``edgeq.runtime.target.vpg_position``) against VPG's code.

The reference is VPG's main.py (andyzeng/visual-pushing-grasping, ``process_actions``),
transcribed below line by line as ``vpg_main_position``: the pixel-to-metre rule and z of
``primitive_position``, and for a push the safe z that replaces it before ``robot.push``. The
hand-worked cases are computed here on paper, not with either function.
"""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.spec import DEFAULT_WORKSPACE
from edgeq.runtime.target import (
    POSITION_RULES,
    action_position,
    check_position_rule,
    coarse_spacing,
    position_by_rule,
    vpg_position,
)

VPG_SIM_WORKSPACE = np.asarray([[-0.724, -0.276], [-0.224, 0.224], [-0.0001, 0.4]])  # main.py, is_sim
VPG_REAL_WORKSPACE = np.asarray([[0.3, 0.748], [-0.224, 0.224], [-0.255, -0.1]])  # main.py, real robot


def vpg_main_position(
    primitive: str,
    best_pix_ind: tuple,
    valid_depth_heightmap: np.ndarray,
    workspace_limits: np.ndarray,
    heightmap_resolution: float,
) -> list:
    """VPG main.py, from ``best_pix_x = ...`` to ``primitive_position[2] = safe_z_position``."""
    best_pix_x = best_pix_ind[2]
    best_pix_y = best_pix_ind[1]
    primitive_position = [
        best_pix_x * heightmap_resolution + workspace_limits[0][0],
        best_pix_y * heightmap_resolution + workspace_limits[1][0],
        valid_depth_heightmap[best_pix_y][best_pix_x] + workspace_limits[2][0],
    ]
    if primitive == "push":
        finger_width = 0.02
        safe_kernel_width = int(np.round((finger_width / 2) / heightmap_resolution))
        h, w = valid_depth_heightmap.shape
        local_region = valid_depth_heightmap[
            max(best_pix_y - safe_kernel_width, 0) : min(best_pix_y + safe_kernel_width + 1, h),
            max(best_pix_x - safe_kernel_width, 0) : min(best_pix_x + safe_kernel_width + 1, w),
        ]
        if local_region.size == 0:
            safe_z_position = workspace_limits[2][0]
        else:
            safe_z_position = np.max(local_region) + workspace_limits[2][0]
        primitive_position[2] = safe_z_position
    return primitive_position


def small_map() -> np.ndarray:
    """6 x 8 heights (m): a 3 cm block at rows 1-2, cols 5-6, a 1 cm one at row 4, col 1."""
    d = np.zeros((6, 8), np.float32)
    d[1:3, 5:7] = 0.03
    d[4, 1] = 0.01
    return d


def test_hand_worked_grasp_and_push() -> None:
    d = small_map()
    ws = VPG_SIM_WORKSPACE
    # grasp at row 2, col 5 with 2 mm cells: x = 5 * 0.002 - 0.724, y = 2 * 0.002 - 0.224, z = 0.03 - 0.0001
    assert vpg_position("grasp", 2, 5, d, ws, 0.002) == pytest.approx((-0.714, -0.220, 0.0299), abs=1e-7)
    # on the table beside it: z is the table (0) + zmin, not the block's top
    assert vpg_position("grasp", 2, 4, d, ws, 0.002) == pytest.approx((-0.716, -0.220, -0.0001), abs=1e-7)
    # push at row 4, col 3 with 5 mm cells: safe kernel round(0.01 / 0.005) = 2 cells, rows 2..5 (clipped
    # to the map), cols 1..5: holds the 1 cm block (4, 1) and the 3 cm block's (2, 5) -> z 0.03 + zmin
    assert vpg_position("push", 4, 3, d, ws, 0.005) == pytest.approx((-0.709, -0.204, 0.0299), abs=1e-7)
    # push at row 5, col 0: rows 3..5, cols 0..2 hold only the 1 cm block
    assert vpg_position("push", 5, 0, d, ws, 0.005) == pytest.approx((-0.724, -0.199, 0.0099), abs=1e-7)
    # the real robot's workspace: x from 0.3, z from -0.255
    real = vpg_position("grasp", 1, 6, d, VPG_REAL_WORKSPACE, 0.002)
    assert real == pytest.approx((0.312, -0.222, -0.225), abs=1e-7)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("res", [0.002, 0.003, 0.005, 0.004])
def test_equals_vpg_main_on_random_maps(seed: int, res: float) -> None:
    """Every cell of a random cluttered map, both primitives, VPG's sim and real workspaces."""
    rng = np.random.default_rng(seed)
    d = np.where(rng.random((30, 40)) < 0.2, rng.uniform(0.0, 0.08, (30, 40)), 0.0).astype(np.float32)
    for ws in (VPG_SIM_WORKSPACE, VPG_REAL_WORKSPACE):
        for primitive in ("push", "grasp"):
            for row in range(0, 30, 3):
                for col in range(0, 40, 3):
                    want = vpg_main_position(primitive, (7, row, col), d, ws, res)
                    got = vpg_position(primitive, row, col, d, ws, res)
                    assert got == pytest.approx(tuple(float(v) for v in want), abs=1e-9)
                    assert all(isinstance(v, float) for v in got)


def test_rules_and_dispatch() -> None:
    assert POSITION_RULES == ("object", "vpg")
    d = np.zeros((224, 224), np.float32)
    d[100:115, 90:105] = 0.03  # a 3 cm cube, chosen at its corner cell
    cell = coarse_spacing(320, 20, True)
    vpg = position_by_rule("vpg", "grasp", 100, 90, 0.0, d, DEFAULT_WORKSPACE, 0.002, cell)
    obj = position_by_rule("object", "grasp", 100, 90, 0.0, d, DEFAULT_WORKSPACE, 0.002, cell)
    assert vpg == vpg_position("grasp", 100, 90, d, DEFAULT_WORKSPACE, 0.002)
    assert obj == action_position("grasp", 100, 90, 0.0, d, DEFAULT_WORKSPACE, 0.002, cell)
    # object: the cube's centre, cell 107, 97 (+ half a cell); vpg: the chosen cell's corner
    assert obj[:2] == pytest.approx((-0.724 + 97.5 * 0.002, -0.224 + 107.5 * 0.002), abs=1e-9)
    assert vpg[:2] == pytest.approx((-0.724 + 90 * 0.002, -0.224 + 100 * 0.002), abs=1e-9)
    for bad in ("VPG", "centre", None, 1):
        with pytest.raises(EdgeqError, match=r"expected one of: object, vpg") as e:
            check_position_rule(bad)
        assert repr(bad) in str(e.value) and "\n" not in str(e.value)
