"""No decision on nothing: camera frames that show too little, poses and intrinsics that are not a
camera, pixels without a reading, frames too large, masked arrays (edgeq.runtime.camera).

The frames are worked out by hand. A camera looks straight down (camera-to-robot rotation
diag(1, -1, -1)) from height ``H`` above (x, y) = (-0.5, 0), the table at z = 0, VPG's
workspace (x -0.724 .. -0.276, y -0.224 .. 0.224, z -0.0001 .. 0.4) at 2 mm cells (224 x 224).
Every table point reads 0 - zmin = -zmin, which VPG's rule turns into 0, so a frame of the bare
table is the all-zero heightmap, and any other value is a point that is not the table.
"""

from __future__ import annotations

import math
import tracemalloc
import warnings
from pathlib import Path
from typing import Any, Tuple

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime import ClosedLoop, Runtime
from edgeq.runtime.bounds import MAX_FRAME_PIXELS, MIN_FRAME_CELLS, POSE_TOLERANCE
from edgeq.runtime.camera import EmptyFrame, check_camera, from_rgbd, min_cells
from edgeq.runtime.preprocess import check_heightmap
from edgeq.runtime.spec import DEFAULT_RESOLUTION, DEFAULT_WORKSPACE

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
N = 320  # pixels a side
CELLS = 224 * 224


def pose(height: float) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = np.diag([1.0, -1.0, -1.0])
    p[:3, 3] = (-0.5, 0.0, height)
    return p


def intrinsics(f: float) -> np.ndarray:
    return np.array([[f, 0, (N - 1) / 2], [0, f, (N - 1) / 2], [0, 0, 1]])


def table(height: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """The bare table seen from ``height``: depth ``height`` at every pixel, grey."""
    return np.full((N, N, 3), 90, np.uint8), np.full((N, N), height, np.float32)


def with_box(height: float = 1.0, f: float = 500.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The table and a 4 x 4 cm box top at z = 0.05 under the camera; its pixels' mask."""
    color, depth = table(height)
    u, v = np.meshgrid(np.arange(N, dtype=np.float64), np.arange(N, dtype=np.float64))
    zc = height - 0.05
    x, y = -0.5 + (u - (N - 1) / 2) / f * zc, -(v - (N - 1) / 2) / f * zc
    box = (np.abs(x + 0.5) <= 0.0199) & (np.abs(y) <= 0.0199)
    depth[box] = zc
    color[box] = (200, 30, 30)
    return color, depth, box


def heightmap(color: Any, depth: Any, k: Any = None, p: Any = None, **kw: Any) -> np.ndarray:
    k = intrinsics(500.0) if k is None else k
    p = pose(1.0) if p is None else p
    return from_rgbd(color, depth, k, p, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION, **kw)[1]


# -- a frame that shows nothing is refused, naming what it showed ----------------------------------
def _far_pose() -> np.ndarray:
    p = pose(1.0)
    p[:3, 3] += 1e30
    return p


#: (frame, intrinsics, pose, depth_scale) -> the counts the refusal must name, worked out by hand
EMPTY = {
    "all-nan": (lambda: table()[1] * np.nan, None, None, 1.0, "0 of 102,400 depth pixels have a reading"),
    "all-inf": (lambda: table()[1] * np.inf, None, None, 1.0, "0 of 102,400 depth pixels have a reading"),
    "uint16-zero": (lambda: np.zeros((N, N), np.uint16), None, None, 0.001, "0 of 102,400"),
    "negative": (lambda: -table()[1], None, None, 1.0, "0 of 102,400"),
    # all 102,400 points 1e30 m away: none inside
    "far-pose": (
        lambda: table()[1],
        None,
        _far_pose(),
        1.0,
        "102,400 of 102,400 depth pixels have a reading, 0 fall inside",
    ),
    # (u - cx) * z / 1e300 = 0: every point on the camera's axis, (x, y) = (-0.5, 0): one cell
    "fx-1e300": (
        lambda: table()[1],
        np.array([[1e300, 0, 159.5], [0, 1e300, 159.5], [0, 0, 1]]),
        None,
        1.0,
        "102,400 fall inside the workspace, filling 1 of 50,176",
    ),
    # metres read as millimetres: 1 mm below the camera, z = 0.999 above the workspace's 0.4 top
    "metres-as-mm": (lambda: table()[1], None, None, 0.001, "0 fall inside"),
    "masked": (lambda: np.ma.masked_all((N, N), np.float32), None, None, 1.0, "0 of 102,400"),
}


@pytest.mark.parametrize("case", sorted(EMPTY))
def test_a_frame_that_shows_no_scene_is_refused_naming_what_it_showed(case: str) -> None:
    make, k, p, scale, words = EMPTY[case]
    color = table()[0]
    with pytest.raises(EmptyFrame) as e:
        heightmap(color, make(), k, p, depth_scale=scale)
    msg = str(e.value)
    assert isinstance(e.value, EdgeqError) and "\n" not in msg
    assert words in msg, msg
    assert f"at least {min_cells(224, 224):,}" in msg and min_cells(224, 224) == math.ceil(0.01 * CELLS)


def test_the_minimum_is_the_stated_share_of_cells() -> None:
    """A camera 1 m above the table, f = 2000: a pixel is 0.5 mm of table, 4 x 4 pixels a cell, so
    ``4 s`` x ``4 s`` pixels fill exactly ``s`` x ``s`` cells when the camera is over a cell's
    centre (s odd: cell (112, 112)'s, at (-0.499, 0.001)) or a cell corner (s even: (-0.5, 0)),
    every pixel centre 0.25 mm inside its cell. 23 x 23 = 529 cells >= 502 (1 %): decided;
    22 x 22 = 484: refused."""
    assert MIN_FRAME_CELLS == 0.01 and min_cells(224, 224) == 502
    for side, ok in ((23, True), (22, False)):
        above = pose(1.0)
        above[:2, 3] = (-0.499, 0.001) if side % 2 else (-0.5, 0.0)
        n = 4 * side
        k = np.array([[2000.0, 0, (n - 1) / 2], [0, 2000.0, (n - 1) / 2], [0, 0, 1]])
        color, depth = np.full((n, n, 3), 90, np.uint8), np.full((n, n), 1.0)
        if ok:
            assert (heightmap(color, depth, k, above) == 0).all()
        else:
            with pytest.raises(EmptyFrame, match=f"filling {side * side} of 50,176"):
                heightmap(color, depth, k, above)


def test_runtime_and_closed_loop_never_decide_on_an_empty_frame() -> None:
    rt = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32")
    color, depth = table()
    blind = depth * np.nan
    with pytest.raises(EmptyFrame, match="0 of 102,400"):
        rt.step_camera(color, blind, intrinsics(500.0), pose(1.0))
    assert rt.previous_action is None and rt.last_coarse is None  # nothing was decided
    loop = ClosedLoop(rt).start()
    loop.submit(color, blind, intrinsics=intrinsics(500.0), pose=pose(1.0))
    with pytest.raises(EmptyFrame):
        loop.wait(timeout=30.0)
    loop.stop(raise_error=False)
    assert loop.stats.decisions == 0  # no target was published
    rt.close()


# -- pixels without a reading ----------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [np.uint16, np.float64])
def test_a_zero_depth_is_no_reading_even_with_the_camera_inside_the_workspace(dtype: Any) -> None:
    """The camera 0.3 m above the table, inside the workspace (z top 0.4): the bare table is the
    all-zero heightmap. VPG's get_heightmap projects a 0 to the camera centre, (-0.5, 0, 0.3),
    adding a 0.3001 m point at cell (112, 112); a 0 is "no return" and must add nothing."""
    scale = 0.001 if dtype == np.uint16 else 1.0
    img = np.full((N, N), 300 if dtype == np.uint16 else 0.3, dtype)  # 0.3 m: 300 mm
    rng = np.random.default_rng(0)
    img[rng.integers(0, N, 3000), rng.integers(0, N, 3000)] = 0
    img[150:170, 150:170] = 0  # a block of no-returns under the camera
    k = intrinsics(300.0)  # 320 px at 0.3 m: 32 x 32 cm of table, 160 x 160 cells
    d = heightmap(table()[0], img, k, pose(0.3), depth_scale=scale)
    assert float(d.max()) < 0.001, (float(d.max()), np.unravel_index(int(np.argmax(d)), d.shape))


def test_masked_pixels_are_no_reading() -> None:
    """The box's pixels hidden by a mask (in the depth, or in the colour image): the camera sees
    only the table around it, so the heightmap is all zeros; unmasked, the box top reads 0.0501."""
    color, depth, box = with_box()
    assert heightmap(color, depth)[112, 112] == pytest.approx(0.0501, abs=1e-6)
    hidden = heightmap(color, np.ma.masked_array(depth, mask=box))
    assert (hidden == 0).all()
    mask = np.repeat(box[:, :, None], 3, axis=2)
    assert (heightmap(np.ma.masked_array(color, mask=mask), depth) == 0).all()
    # a heightmap (Runtime.step's input): a masked cell is empty, as NaN is
    hm = np.full((224, 224), 0.03, np.float32)
    cells = np.zeros((224, 224), bool)
    cells[10:20, 30:40] = True
    _, got = check_heightmap(np.zeros((224, 224, 3), np.uint8), np.ma.masked_array(hm, cells), (224, 224))
    assert (got[cells] == 0).all() and (got[~cells] == np.float32(0.03)).all()


def test_float64_1e300_is_named_as_it_is_without_a_numpy_warning() -> None:
    color, depth = table()
    huge = depth.astype(np.float64) * 1e300
    rt = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32")
    hm = np.zeros((224, 224), np.float64)
    hm[5, 5] = 1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(EdgeqError, match=r"depth image max 1e\+300"):
            heightmap(color, huge)
        with pytest.raises(EdgeqError, match=r"= inf m is not accepted"):  # 1e306 x 1000: said, not warned
            heightmap(color, depth.astype(np.float64) * 1e306, depth_scale=1000.0)
        with pytest.raises(EdgeqError, match=r"depth max 1e\+300 m is not a height above the table"):
            rt.step(np.zeros((224, 224, 3), np.uint8), hm)
    rt.close()


# -- a camera: proper rotations, pinhole intrinsics, a bounded frame ---------------------------------
def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_poses_must_be_proper_rotations_within_the_stated_tolerance() -> None:
    k = intrinsics(500.0)
    good = pose(1.0)
    good[:3, :3] = good[:3, :3] @ _rotation(0.3)
    check_camera(k, good)
    near = good.copy()
    near[0, 0] += POSE_TOLERANCE / 4  # R R^T - I moves by about twice that: within the tolerance
    check_camera(k, near)
    for bad, words in (
        (good @ np.diag([1.0, 1.0, -1.0, 1.0]), "determinant -1"),  # a reflection: mirrors the heightmap
        (good @ np.diag([-1.0, 1.0, 1.0, 1.0]), "determinant -1"),
        (np.diag([1.01, 1.0, 1.0, 1.0]) @ good, r"R R\^T differs from I by 0.0201"),  # 1.01**2 - 1
    ):
        with pytest.raises(EdgeqError, match=words):
            check_camera(k, bad)
    far = good.copy()
    far[0, 0] += 4 * POSE_TOLERANCE
    with pytest.raises(EdgeqError, match="not a rigid transform"):
        check_camera(k, far)


@pytest.mark.parametrize(
    "k, words",
    [
        ([[500.0, 2.0, 159.5], [0, 500.0, 159.5], [0, 0, 1]], "skew 2"),
        ([[500.0, 0, 159.5], [1.0, 500.0, 159.5], [0, 0, 1]], "K[1][0] 1"),
        ([[500.0, 0, 159.5], [0, 500.0, 159.5], [0, 0, 2]], "last row [0.0, 0.0, 2.0]"),
        ([[500.0, 0, 159.5], [0, 500.0, 159.5], [0.1, 0, 1]], "last row"),
        (np.ma.masked_array(intrinsics(500.0), mask=np.eye(3, dtype=bool)), "masked"),
    ],
)
def test_intrinsics_must_be_a_pinhole_matrix(k: Any, words: str) -> None:
    color, depth = table()
    with pytest.raises(EdgeqError) as e:
        heightmap(color, depth, k)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_a_frame_above_the_bound_is_refused_before_any_work() -> None:
    assert MAX_FRAME_PIXELS == 4096 * 4096
    big = np.zeros((4097, 4097), np.uint16)
    tracemalloc.start()
    try:
        with pytest.raises(EdgeqError, match="16,785,409 pixels.*at most 16,777,216"):
            from_rgbd(
                np.zeros((1, 1, 3), np.uint8), big, intrinsics(500.0), pose(1.0), DEFAULT_WORKSPACE, 0.002
            )
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20  # nothing of the frame's size was allocated (the float64 copy is 134 MB)
