"""Action positions (``edgeq.runtime.target``) on hand-made heightmaps with known object centres.

Heightmaps are drawn here from first principles, not with the code under test: cell ``(r, c)``
is the column over the point ``x = xmin + (c + 0.5) res``, ``y = ymin + (r + 0.5) res`` (VPG's
binning by floor, edgeq's rasterizer), and a block fills the cells whose centre lies inside its
footprint. Exact cases: a point-symmetric footprint centred on a point of the half-cell lattice
(a cell centre or a cell corner), with no cell centre on its outline, fills a point-symmetric set
of cells, whose mean is the true centre to rounding. General case: an axis-aligned rectangle
fills a product of two runs of consecutive cells; the mean of a run of integers in
``[u - a, u + a]`` is within 0.5 of ``u``, so each coordinate is within ``res / 2`` of the
true centre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.spec import DEFAULT_WORKSPACE, ModelSpec
from edgeq.runtime.target import (
    MAX_OPENING,
    OBJECT_HEIGHT,
    action_position,
    coarse_spacing,
    object_centre,
    push_height,
)

WS = DEFAULT_WORKSPACE
RES = 0.002
H = W = 224
CELL = coarse_spacing(320, 20, True)  # 319 / 19 = 16.79 cells between coarse samples
ZMIN = WS[2][0]
EXACT = 1e-9


def cell_centres() -> tuple:
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    return WS[0][0] + (cols + 0.5) * RES, WS[1][0] + (rows + 0.5) * RES


def block(
    depth: np.ndarray, x0: float, y0: float, length: float, width: float, yaw_deg: float, height: float
) -> None:
    """Raise the cells whose centre lies in a ``length`` x ``width`` rectangle at (x0, y0), long side
    at yaw."""
    x, y = cell_centres()
    a = math.radians(yaw_deg)
    u = (x - x0) * math.cos(a) + (y - y0) * math.sin(a)
    v = -(x - x0) * math.sin(a) + (y - y0) * math.cos(a)
    inside = (np.abs(u) < length / 2) & (np.abs(v) < width / 2)
    depth[inside] = np.maximum(depth[inside], height)


def disc(depth: np.ndarray, x0: float, y0: float, radius: float, height: float) -> None:
    x, y = cell_centres()
    inside = (x - x0) ** 2 + (y - y0) ** 2 < radius**2
    depth[inside] = np.maximum(depth[inside], height)


def pixel_of(x: float, y: float) -> tuple:
    return int(math.floor((y - WS[1][0]) / RES)), int(math.floor((x - WS[0][0]) / RES))


def on_lattice(i: int, j: int, half: bool = False) -> tuple:
    """(x, y) of cell (i, j)'s centre, or of its lower corner with ``half``."""
    d = 0.0 if half else 0.5
    return WS[0][0] + (j + d) * RES, WS[1][0] + (i + d) * RES


def grasp(depth: np.ndarray, row: int, col: int, angle: float = 0.0) -> tuple:
    return action_position("grasp", row, col, angle, depth, WS, RES, CELL)


# -- grasps: the centre of the object under the chosen cell ------------------------------------------
@pytest.mark.parametrize("yaw", [0.0, 30.0, 112.5])
@pytest.mark.parametrize("offset", [(0, 0), (6, -4), (-9, 11), (14, 3)])  # chosen cell vs centre, cells
def test_grasp_goes_to_the_centre_of_a_turned_block(yaw: float, offset: tuple) -> None:
    """A long box (5 x 2.5 x 2.5 cm) turned by ``yaw``, centred on a cell centre; the chosen cell
    on it, on its edge or beside it (within one coarse cell): the target is its centre, exactly."""
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(101, 117)
    block(depth, x0, y0, 0.05, 0.025, yaw, 0.025)
    for angle in (0.0, 67.5, 90.0):
        x, y, z = grasp(depth, 101 + offset[0], 117 + offset[1], angle)
        assert (x, y) == pytest.approx((x0, y0), abs=EXACT)
        assert z == pytest.approx(0.025 + ZMIN, abs=1e-7)  # the block's top, where (x, y) is


def test_grasp_centre_of_a_cylinder_on_a_cell_corner() -> None:
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(60, 170, half=True)
    disc(depth, x0, y0, 0.015, 0.04)
    x, y, z = grasp(depth, 52, 178, 45.0)
    assert (x, y) == pytest.approx((x0, y0), abs=EXACT)
    assert z == pytest.approx(0.04 + ZMIN, abs=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_grasp_centre_of_an_off_lattice_block_within_half_a_cell(seed: int) -> None:
    """Anywhere off the lattice: each coordinate within res / 2 of the true centre (docstring)."""
    rng = np.random.default_rng(seed)
    depth = np.zeros((H, W), np.float32)
    x0, y0 = -0.5 + rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)
    lx, ly = rng.uniform(0.02, 0.05, size=2)
    block(depth, x0, y0, lx, ly, 0.0, 0.03)
    r, c = pixel_of(x0 + rng.uniform(-0.01, 0.01), y0 + rng.uniform(-0.01, 0.01))
    x, y, _ = grasp(depth, r, c)
    assert abs(x - x0) <= RES / 2 + EXACT and abs(y - y0) <= RES / 2 + EXACT


def test_grasp_takes_the_block_under_the_cell_when_the_fingers_pass_its_neighbour() -> None:
    """Two cubes 2 mm apart along x (one empty column between them). Jaw across the pair
    (90 deg): the fingers' band is 1 cm either side of the chosen cube's centre along x, clear of
    the neighbour (1.7 cm away): that cube's centre. Jaw along the pair (0 deg): a finger would
    land on the neighbour (band 5.5 cm each way), so the chosen cell stays."""
    depth = np.zeros((H, W), np.float32)
    xa, ya = on_lattice(112, 100)
    xb = xa + 0.032  # 3 cm cube + 2 mm gap
    block(depth, xa, ya, 0.03, 0.03, 0.0, 0.03)
    block(depth, xb, ya, 0.03, 0.03, 0.0, 0.03)
    assert grasp(depth, 112, 104, 90.0)[:2] == pytest.approx((xa, ya), abs=EXACT)
    assert grasp(depth, 112, 113, 90.0)[:2] == pytest.approx(
        (xb, ya), abs=EXACT
    )  # the right cube's left edge
    assert grasp(depth, 112, 113, 270.0)[:2] == pytest.approx((xb, ya), abs=EXACT)
    assert grasp(depth, 112, 104, 0.0) == pytest.approx(vpg_cell(depth, 112, 104), abs=EXACT)
    assert grasp(depth, 112, 104, 45.0) == pytest.approx(vpg_cell(depth, 112, 104), abs=EXACT)


@pytest.mark.parametrize("distance, clear", [(27, False), (28, True)])
def test_finger_band_ends_at_half_the_opening_plus_a_finger(distance: int, clear: bool) -> None:
    """A one-cell post on the closing axis, ``distance`` cells from the cube's centre: the band
    reaches (0.09 / 2 + 0.01) / 0.002 = 27.5 cells along the axis, 5 across it."""
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(100, 100)
    block(depth, x0, y0, 0.03, 0.03, 0.0, 0.03)  # cells 93..107
    depth[100, 100 + distance] = 0.02
    want = (x0, y0) if clear else on_lattice(100, 100)
    assert grasp(depth, 100, 100, 0.0)[:2] == pytest.approx(want, abs=EXACT)
    assert grasp(depth, 100, 100, 90.0)[:2] == pytest.approx((x0, y0), abs=EXACT)  # across: 27 > 5 cells


def test_region_whose_centre_is_off_it_keeps_the_cell() -> None:
    """Five touching cubes in an L (one region): its mean, 1.8 cm from the corner cube's centre
    in x and in y, lies on the table (the corner cube ends at 1.5 cm), so it is not one object."""
    depth = np.zeros((H, W), np.float32)
    xa, ya = on_lattice(100, 100)
    for dx, dy in ((0, 0), (0.03, 0), (0.06, 0), (0, 0.03), (0, 0.06)):
        block(depth, xa + dx, ya + dy, 0.03, 0.03, 0.0, 0.03)
    assert depth[109, 109] == 0.0  # the mean's cell: table
    assert object_centre(depth, 109, 109, 45.0, RES, CELL) is None


# -- grasps: when the chosen cell stays the target ---------------------------------------------------
def vpg_cell(depth: np.ndarray, row: int, col: int) -> tuple:
    x, y = on_lattice(row, col)
    return (x, y, float(depth[row, col]) + ZMIN)


def test_no_object_within_a_coarse_cell_keeps_the_cell() -> None:
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(100, 100)
    block(depth, x0, y0, 0.03, 0.03, 0.0, 0.03)  # cells 93..107
    r, c = 100, 107 + int(CELL) + 1  # 17 cells beyond its edge: outside the sample's support
    assert grasp(depth, r, c) == pytest.approx(vpg_cell(depth, r, c), abs=EXACT)
    assert grasp(np.zeros((H, W), np.float32), 5, 7) == pytest.approx(vpg_cell(depth, 5, 7), abs=EXACT)
    low = np.full((H, W), OBJECT_HEIGHT, np.float32)  # "higher than" the object height: none here
    assert grasp(low, 100, 100) == pytest.approx(vpg_cell(low, 100, 100), abs=EXACT)


def test_clutter_merged_into_one_region_keeps_the_cell() -> None:
    """A touching row of three cubes along y (9 x 3 cm): the jaws (along x) could take it, but its
    centre is 4.5 cm (> one coarse cell, 3.36 cm) from a cell on an end cube: not one object."""
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(112, 112)
    block(depth, x0, y0, 0.03, 0.09, 0.0, 0.03)
    r, c = pixel_of(x0, y0 + 0.045 - 0.005)
    assert grasp(depth, r, c, 0.0) == pytest.approx(vpg_cell(depth, r, c), abs=EXACT)
    # A cell near its middle: within one coarse cell of the region's centre, taken as one object.
    assert grasp(depth, 112 + 8, 112, 0.0)[:2] == pytest.approx((x0, y0), abs=EXACT)


def test_wider_than_the_open_jaw_along_the_closing_axis_keeps_the_cell() -> None:
    """A 9.7 x 2.5 cm bar along x: across it (90 deg) it fits the 9 cm opening, along it (0) not."""
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(120, 110)
    block(depth, x0, y0, 0.097, 0.025, 0.0, 0.025)  # 49 cells long
    r, c = 120, 110 + 6
    assert grasp(depth, r, c, 90.0)[:2] == pytest.approx((x0, y0), abs=EXACT)
    assert grasp(depth, r, c, 270.0)[:2] == pytest.approx((x0, y0), abs=EXACT)
    assert grasp(depth, r, c, 0.0) == pytest.approx(vpg_cell(depth, r, c), abs=EXACT)
    assert MAX_OPENING < 0.098


def test_region_reaching_beyond_the_jaws_reach_keeps_the_cell() -> None:
    """A 20 cm wall: it runs out of the 9 cm window around the cell, so it is not one object."""
    depth = np.zeros((H, W), np.float32)
    x0, y0 = on_lattice(112, 112)
    block(depth, x0, y0, 0.02, 0.20, 0.0, 0.03)
    assert object_centre(depth, 112, 112, 0.0, RES, CELL) is None


def test_object_cut_by_the_map_edge_is_still_an_object() -> None:
    """A block half off the heightmap: the centre of what is seen (the window is cut by the map)."""
    depth = np.zeros((H, W), np.float32)
    block(depth, WS[0][0], on_lattice(50, 0)[1], 0.03, 0.03, 0.0, 0.03)  # cells 0..6 (x), 43..57 (y)
    fr, fc = object_centre(depth, 50, 2, 0.0, RES, CELL)
    assert (fr, fc) == pytest.approx((50.0, 3.0), abs=EXACT)


# -- pushes: VPG's start cell, VPG's safe z ---------------------------------------------------------
def test_push_keeps_the_cell_and_takes_the_safe_z() -> None:
    """z = highest height within round(0.01 / res) = 5 cells each way (VPG), + zmin."""
    depth = np.zeros((H, W), np.float32)
    depth[100, 100] = 0.01
    depth[95, 105] = 0.04  # 5 cells away both ways: inside the window
    depth[100, 106] = 0.09  # 6 cells away: outside
    x, y, z = action_position("push", 100, 100, 45.0, depth, WS, RES, CELL)
    assert (x, y) == pytest.approx(on_lattice(100, 100), abs=EXACT)
    assert z == pytest.approx(0.04 + ZMIN, abs=1e-7)
    assert push_height(depth, 0, 0, RES) == 0.0  # window clipped at the map's corner
    block(depth, *on_lattice(100, 100), 0.03, 0.03, 0.0, 0.03)  # a block there: never the centroid
    assert action_position("push", 100, 100, 0.0, depth, WS, RES, CELL)[:2] == pytest.approx(
        on_lattice(100, 100), abs=EXACT
    )


# -- the runtime's Action --------------------------------------------------------------------------
def test_postprocessor_action_keeps_vpg_pixel_and_refines_position() -> None:
    """A planted grasp maximum at coarse (10, 10), rotation 0: heightmap pixel (120, 120)
    (test_decoding.py's hand numbers). A cube centred 7 cells below and 5 right of it: the
    Action's pixel and key are VPG's, its position the cube's centre."""
    post = Postprocessor(ModelSpec())
    net = np.zeros((16, 2, 20, 20), dtype=np.float32)
    net[0, 1, 10, 10] = 2.0
    depth = np.zeros((224, 224), dtype=np.float32)
    x0, y0 = on_lattice(127, 125)
    block(depth, x0, y0, 0.03, 0.03, 0.0, 0.03)
    action, _ = post.decide(net, depth)
    assert action.pixel == (120, 120) and action.key() == (1, 0, 120, 120)
    assert action.position == pytest.approx((x0, y0, 0.03 + ZMIN), abs=1e-7)
    assert CELL == pytest.approx(319 / 19)


# -- the simulator goes where the Action says ------------------------------------------------------
def test_simulator_grasps_at_the_refined_position() -> None:
    """A long box placed (not dropped) on the simulated table, centred on a cell centre, long side
    at 100 deg: its rasterized heightmap gives its centre exactly (module docstring), and
    ``SimEnv.execute`` closes the jaws (along x, 10 deg off across the box) there and takes it,
    for a planted grasp at pixel (120, 120), 1.7 cm from the centre."""
    pytest.importorskip("pybullet")
    from edgeq.sim import SimEnv
    from edgeq.sim.shapes import SHAPES

    x0, y0 = on_lattice(127, 125)
    with SimEnv(seed=0, num_objects=0) as env:
        env.clear()
        env.add_object("long_box", (x0, y0, SHAPES["long_box"].rest_z), (0.0, 0.0, math.radians(100.0)))
        _, depth = env.heightmap()
        post = Postprocessor(ModelSpec())
        net = np.zeros((16, 2, 20, 20), dtype=np.float32)
        net[0, 1, 10, 10] = 2.0  # grasp, rotation 0: pixel (120, 120) (test_decoding.py)
        action, _ = post.decide(net, depth)
        assert action.pixel == (120, 120) and action.angle_deg == 0.0
        assert action.position == pytest.approx((x0, y0, 0.025 + ZMIN), abs=1e-6)
        result = env.execute(action)
        assert result.success and result.object_name.startswith("long_box")
        assert result.position[:2] == pytest.approx(action.position[:2], abs=RES)
