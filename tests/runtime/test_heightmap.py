"""edgeq.runtime.camera.from_rgbd: a camera looking straight down at a box on the table (hand-worked).

Camera 1 m above (x, y) = (-0.5, 0), optical axis down: camera-to-robot rotation diag(1, -1, -1).
Pinhole fx = fy = 1000, 640 x 640 px (0.95 mm per pixel on the box top, finer than the 2 mm
cells). A box top at z = 0.05 spans x in [-0.5199, -0.4801], y in [-0.0199, 0.0199]: with VPG's
workspace (xmin -0.724, ymin -0.224, zmin -0.0001) and 2 mm cells, columns
floor((x + 0.724) / 0.002) = 102..121 and rows floor((y + 0.224) / 0.002) = 102..121 hold its
top, height 0.05 + 0.0001 = 0.0501; the table elsewhere reads 0 + 0.0001.
"""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.camera import from_rgbd, heightmap_shape
from edgeq.runtime.spec import DEFAULT_RESOLUTION, DEFAULT_WORKSPACE

F, N = 1000.0, 640
K = np.array([[F, 0, (N - 1) / 2], [0, F, (N - 1) / 2], [0, 0, 1]])
POSE = np.eye(4)
POSE[:3, :3] = np.diag([1.0, -1.0, -1.0])
POSE[:3, 3] = (-0.5, 0.0, 1.0)
BOX = (-0.5199, -0.4801, -0.0199, 0.0199, 0.05)  # x0, x1, y0, y1, top


def render() -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(N, dtype=np.float64), np.arange(N, dtype=np.float64))
    rx, ry = (u - K[0, 2]) / F, (v - K[1, 2]) / F  # camera ray per unit depth
    depth = np.full((N, N), 1.0)  # table at z = 0: 1 m from the camera
    zc = 1.0 - BOX[4]
    x, y = -0.5 + rx * zc, 0.0 - ry * zc  # robot-frame point on the box-top plane
    on_top = (x >= BOX[0]) & (x <= BOX[1]) & (y >= BOX[2]) & (y <= BOX[3])
    depth[on_top] = zc
    color = np.full((N, N, 3), 60, dtype=np.uint8)
    color[on_top] = (200, 30, 30)
    return color, depth.astype(np.float32)


def test_box_height_at_the_right_cells() -> None:
    color, depth = render()
    chm, dhm = from_rgbd(color, depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    assert dhm.shape == (224, 224) and chm.shape == (224, 224, 3) and dhm.dtype == np.float32
    box = np.zeros((224, 224), dtype=bool)
    box[102:122, 102:122] = True
    np.testing.assert_allclose(dhm[box], 0.0501, atol=1e-6)
    np.testing.assert_allclose(dhm[~box], 0.0001, atol=1e-6)
    assert (chm[box] == (200, 30, 30)).all() and (chm[~box] == 60).all()


def test_nan_pixels_and_cells_outside_the_view_are_zero() -> None:
    color, depth = render()
    depth[:, : N // 2] = np.nan  # left half of the image has no depth: x < -0.5 unseen
    _, dhm = from_rgbd(color, depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    # camera column N/2 looks at x = -0.5 + 0.5/1000 * z: cells of x < -0.5 saw nothing
    assert (dhm[:, :111] == 0).all()
    assert (dhm[102:122, 112:122] == pytest.approx(0.0501, abs=1e-6))
    assert np.isfinite(dhm).all()


def test_bad_camera_inputs() -> None:
    color, depth = render()
    with pytest.raises(EdgeqError, match="intrinsics shape"):
        from_rgbd(color, depth, K[:2], POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    with pytest.raises(EdgeqError, match="camera_pose shape"):
        from_rgbd(color, depth, K, POSE[:3], DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    with pytest.raises(EdgeqError, match="color image"):
        from_rgbd(color[:10], depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    assert heightmap_shape(DEFAULT_WORKSPACE, DEFAULT_RESOLUTION) == (224, 224)


def hand_heightmap() -> tuple[np.ndarray, np.ndarray]:
    """The heightmap of :func:`render`'s frame, worked out by hand (module docstring), not by edgeq."""
    depth = np.full((224, 224), 0.0001, dtype=np.float32)  # the table, 0.1 mm above zmin
    color = np.full((224, 224, 3), 60, dtype=np.uint8)
    depth[102:122, 102:122] = 0.0501  # the box top: rows (y) and columns (x) 102..121
    color[102:122, 102:122] = (200, 30, 30)
    return color, depth


def test_step_camera_acts_on_the_hand_worked_heightmap(onnx_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq import Runtime

    rt = Runtime(onnx_path, backend="ort-fp32")
    a = rt.step_camera(*render(), K, POSE, previous=None)
    q_camera = rt.last_q
    b = rt.step(*hand_heightmap(), previous=None)
    assert (a.primitive, a.rotation, a.pixel) == (b.primitive, b.rotation, b.pixel)
    # depth from the camera is float32 metres through a pose: equal to the hand value within 1e-7 m
    assert a.q == pytest.approx(b.q, abs=1e-5) and a.position == pytest.approx(b.position, abs=1e-6)
    np.testing.assert_allclose(q_camera, rt.last_q, rtol=0, atol=1e-4)
    row, col = a.pixel
    assert 102 - 12 <= row <= 121 + 12 and 102 - 12 <= col <= 121 + 12  # the policy acts at the box
