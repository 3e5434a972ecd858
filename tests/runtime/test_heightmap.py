"""edgeq.runtime.camera.from_rgbd: a camera looking straight down at a box on the table (hand-worked).

Camera 1 m above (x, y) = (-0.5, 0), optical axis down: camera-to-robot rotation diag(1, -1, -1).
Pinhole fx = fy = 1000, 640 x 640 px (0.95 mm per pixel on the box top, finer than the 2 mm
cells). A box top at z = 0.05 spans x in [-0.5199, -0.4801], y in [-0.0199, 0.0199]: with VPG's
workspace (xmin -0.724, ymin -0.224, zmin -0.0001) and 2 mm cells, columns
floor((x + 0.724) / 0.002) = 102..121 and rows floor((y + 0.224) / 0.002) = 102..121 hold its
top, height 0.05 + 0.0001 = 0.0501. The table lies exactly at z = 0, so its cells read
0 - zmin = 0.0001 = -zmin, which VPG's ``get_heightmap`` turns into NaN and its main loop into 0:
the table reads 0 (as does every empty cell).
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
# The same box moved off the heightmap's centre along both axes by different amounts (columns
# floor((x + 0.724) / 0.002) = 82..101, rows floor((y + 0.224) / 0.002) = 132..151), with the camera
# moved over it (so the box hides no table cell): no mirror line through the heightmap's centre maps
# the scene onto itself, so no two rotations tie exactly in Q.
OFF_BOX = (-0.5599, -0.5201, 0.0401, 0.0799, 0.05)
OFF_CELLS = (slice(132, 152), slice(82, 102))
OFF_POSE = POSE.copy()
OFF_POSE[:3, 3] = (-0.54, 0.06, 1.0)


def render(box: tuple = BOX, pose: np.ndarray = POSE) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(N, dtype=np.float64), np.arange(N, dtype=np.float64))
    rx, ry = (u - K[0, 2]) / F, (v - K[1, 2]) / F  # camera ray per unit depth
    depth = np.full((N, N), 1.0)  # table at z = 0: 1 m from the camera
    zc = 1.0 - box[4]
    cx, cy = pose[0, 3], pose[1, 3]
    x, y = cx + rx * zc, cy - ry * zc  # robot-frame point on the box-top plane
    on_top = (x >= box[0]) & (x <= box[1]) & (y >= box[2]) & (y <= box[3])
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
    assert (dhm[~box] == 0).all()  # VPG's rule: exactly -zmin (a point at z = 0) -> NaN -> 0
    assert (chm[box] == (200, 30, 30)).all() and (chm[~box] == 60).all()


def test_nan_pixels_and_cells_outside_the_view_are_zero() -> None:
    color, depth = render()
    depth[:, : N // 2] = np.nan  # left half of the image has no depth: x < -0.5 unseen
    _, dhm = from_rgbd(color, depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    # camera column N/2 looks at x = -0.5 + 0.5/1000 * z: cells of x < -0.5 saw nothing
    assert (dhm[:, :111] == 0).all()
    assert dhm[102:122, 112:122] == pytest.approx(0.0501, abs=1e-6)
    assert np.isfinite(dhm).all()


def test_bad_camera_inputs() -> None:
    color, depth = render()
    with pytest.raises(EdgeqError, match="intrinsics"):
        from_rgbd(color, depth, K[:2], POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    with pytest.raises(EdgeqError, match="camera_pose"):
        from_rgbd(color, depth, K, POSE[:3], DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    with pytest.raises(EdgeqError, match="color image"):
        from_rgbd(color[:10], depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    assert heightmap_shape(DEFAULT_WORKSPACE, DEFAULT_RESOLUTION) == (224, 224)


def hand_heightmap(cells: tuple = (slice(102, 122), slice(102, 122))) -> tuple[np.ndarray, np.ndarray]:
    """The heightmap of :func:`render`'s frame, worked out by hand (module docstring), not by edgeq:
    ``cells`` are the box top's rows (y) and columns (x), 102..121 for :data:`BOX`."""
    depth = np.zeros((224, 224), dtype=np.float32)  # the table at z = 0: VPG's rule gives 0
    color = np.full((224, 224, 3), 60, dtype=np.uint8)
    depth[cells] = 0.0501
    color[cells] = (200, 30, 30)
    return color, depth


#: Q error between the camera path and the hand-worked heightmap: the camera's float32 depth through
#: a pose puts heights within 1e-7 m of the hand values, and the network's fp32 rounding adds its own.
CAMERA_Q_ERROR = 1e-4


def test_step_camera_acts_on_the_hand_worked_heightmap(onnx_path) -> None:  # type: ignore[no-untyped-def]
    from decisions import assert_same_decision

    from edgeq import Runtime

    rt = Runtime(onnx_path, backend="ort-fp32")
    a = rt.step_camera(*render(OFF_BOX, OFF_POSE), K, OFF_POSE, previous=None)
    q_camera = rt.last_q
    b = rt.step(*hand_heightmap(OFF_CELLS), previous=None)
    np.testing.assert_allclose(q_camera, rt.last_q, rtol=0, atol=CAMERA_Q_ERROR)
    assert_same_decision(a.key(), rt.last_q, CAMERA_Q_ERROR)
    assert_same_decision(b.key(), rt.last_q, 0.0)
    assert a.q == pytest.approx(b.q, abs=CAMERA_Q_ERROR) and a.position == pytest.approx(b.position, abs=1e-6)
    row, col = a.pixel
    assert 132 - 12 <= row <= 151 + 12 and 82 - 12 <= col <= 101 + 12  # the policy acts at the box


# -- VPG's get_heightmap, ported line by line (utils.py of andyzeng/visual-pushing-grasping) ----------
def vpg_get_heightmap(color_img, depth_img, cam_intrinsics, cam_pose, workspace_limits, heightmap_resolution):  # type: ignore[no-untyped-def]
    heightmap_size = np.round(
        (
            (workspace_limits[1][1] - workspace_limits[1][0]) / heightmap_resolution,
            (workspace_limits[0][1] - workspace_limits[0][0]) / heightmap_resolution,
        )
    ).astype(int)
    im_h, im_w = depth_img.shape
    pix_x, pix_y = np.meshgrid(np.linspace(0, im_w - 1, im_w), np.linspace(0, im_h - 1, im_h))
    cam_pts_x = np.multiply(pix_x - cam_intrinsics[0][2], depth_img / cam_intrinsics[0][0])
    cam_pts_y = np.multiply(pix_y - cam_intrinsics[1][2], depth_img / cam_intrinsics[1][1])
    cam_pts_z = depth_img.copy()
    surface_pts = np.concatenate(
        (cam_pts_x.reshape(-1, 1), cam_pts_y.reshape(-1, 1), cam_pts_z.reshape(-1, 1)), axis=1
    )
    color_pts = color_img.reshape(-1, 3)
    surface_pts = np.transpose(
        np.dot(cam_pose[0:3, 0:3], np.transpose(surface_pts))
        + np.tile(cam_pose[0:3, 3:], (1, surface_pts.shape[0]))
    )
    sort_z_ind = np.argsort(surface_pts[:, 2], kind="stable")
    surface_pts, color_pts = surface_pts[sort_z_ind], color_pts[sort_z_ind]
    valid = (
        (surface_pts[:, 0] >= workspace_limits[0][0])
        & (surface_pts[:, 0] < workspace_limits[0][1])
        & (surface_pts[:, 1] >= workspace_limits[1][0])
        & (surface_pts[:, 1] < workspace_limits[1][1])
        & (surface_pts[:, 2] < workspace_limits[2][1])
    )
    surface_pts, color_pts = surface_pts[valid], color_pts[valid]
    color_heightmap = np.zeros((heightmap_size[0], heightmap_size[1], 3), dtype=np.uint8)
    depth_heightmap = np.zeros(heightmap_size)
    hx = np.floor((surface_pts[:, 0] - workspace_limits[0][0]) / heightmap_resolution).astype(int)
    hy = np.floor((surface_pts[:, 1] - workspace_limits[1][0]) / heightmap_resolution).astype(int)
    color_heightmap[hy, hx] = color_pts
    depth_heightmap[hy, hx] = surface_pts[:, 2]
    z_bottom = workspace_limits[2][0]
    depth_heightmap = depth_heightmap - z_bottom
    depth_heightmap[depth_heightmap < 0] = 0
    depth_heightmap[depth_heightmap == -z_bottom] = np.nan
    return color_heightmap, depth_heightmap


@pytest.mark.parametrize("zmin", [-0.0001, 0.0, 0.01])
def test_matches_vpg_get_heightmap_also_on_the_floor(zmin: float) -> None:
    color, depth = render()
    ws = ((DEFAULT_WORKSPACE[0]), (DEFAULT_WORKSPACE[1]), (zmin, DEFAULT_WORKSPACE[2][1]))
    vc, vd = vpg_get_heightmap(color, depth.astype(np.float64), K, POSE, ws, DEFAULT_RESOLUTION)
    vd[np.isnan(vd)] = 0  # VPG's main loop: valid_depth_heightmap[np.isnan(...)] = 0
    c, d = from_rgbd(color, depth, K, POSE, ws, DEFAULT_RESOLUTION)
    np.testing.assert_array_equal(d, vd.astype(np.float32))
    np.testing.assert_array_equal(c, vc)
    # the box top is z - zmin; the table reads 0 when zmin < 0 (exactly -zmin) and when zmin >= 0
    assert float(d[110, 110]) == pytest.approx(0.05 - zmin, abs=1e-6) and float(d[10, 10]) == 0.0


def test_depth_scale_multiplies_the_depth_image_as_vpg() -> None:
    """VPG's main loop: depth_img * robot.cam_depth_scale before get_heightmap. A millimetre
    uint16 image with scale 0.001 gives the heightmap of the same frame in metres."""
    color, depth = render()
    mm = np.round(depth.astype(np.float64) * 1000).astype(np.uint16)  # 1000 and 950 mm: exact
    a = from_rgbd(color, mm, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION, depth_scale=0.001)
    b = from_rgbd(color, mm.astype(np.float64) * 0.001, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    np.testing.assert_array_equal(a[1], b[1])
    # scale 2: every point twice as far along its ray; half of it is the image of depth / 2 ... in metres
    c = from_rgbd(color, depth / 2, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION, depth_scale=2.0)
    d = from_rgbd(color, depth, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    np.testing.assert_array_equal(c[1], d[1])


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"depth_scale": float("nan")}, "depth_scale nan"),
        ({"depth_scale": 0.0}, "depth_scale 0.0"),
        ({"depth_scale": -0.001}, "depth_scale -0.001"),
        ({"depth_scale": float("inf")}, "depth_scale inf"),
        ({"resolution": float("nan")}, "resolution nan"),
        ({"resolution": float("inf")}, "resolution inf"),
        ({"resolution": 0.0}, "resolution 0.0"),
        ({"workspace": ((-0.7, float("inf")), (-0.2, 0.2), (0, 0.4))}, "workspace"),
        ({"workspace": ((-0.7, float("nan")), (-0.2, 0.2), (0, 0.4))}, "workspace"),
        ({"workspace": ((0.3, -0.2), (-0.2, 0.2), (0, 0.4))}, "min < max"),
    ],
)
def test_bad_numbers_are_refused(kw: dict, words: str) -> None:
    color, depth = render()
    args = {"workspace": DEFAULT_WORKSPACE, "resolution": DEFAULT_RESOLUTION, **kw}
    with pytest.raises(EdgeqError, match="not accepted") as info:
        from_rgbd(color, depth, K, POSE, **args)
    assert words in str(info.value) and "\n" not in str(info.value)


def test_millimetres_without_a_scale_are_refused() -> None:
    color, depth = render()
    with pytest.raises(EdgeqError, match="depth_scale 0.001"):
        from_rgbd(color, depth * 1000, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
