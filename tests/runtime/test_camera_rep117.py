"""ROS REP 117 depth markers (+Inf beyond range, -Inf too close, NaN no
measurement) are legal "no point here" values. The reference is VPG's ``get_heightmap`` (ported
line by line in ``test_heightmap``): run on the same frame, and on the frame with those pixels
removed (their depth set to 0: the point is the camera centre, above the workspace's z top,
which VPG's rule drops). All three must be the same heightmap, and the same as edgeq's.
"""

from __future__ import annotations

import numpy as np
import pytest
from decisions import assert_same_decision

from edgeq.errors import EdgeqError
from edgeq.runtime.camera import EmptyFrame, from_rgbd
from edgeq.runtime.spec import DEFAULT_RESOLUTION, DEFAULT_WORKSPACE

from .test_heightmap import (
    CAMERA_Q_ERROR,
    OFF_BOX,
    OFF_CELLS,
    OFF_POSE,
    POSE,
    K,
    hand_heightmap,
    render,
    vpg_get_heightmap,
)


def _marked(kinds: tuple) -> tuple:
    """render()'s frame with REP 117 markers at scattered pixels (some on the box top) and in a band."""
    color, depth = render()
    rng = np.random.default_rng(117)
    mask = np.zeros(depth.shape, dtype=bool)
    mask[rng.integers(0, depth.shape[0], 4000), rng.integers(0, depth.shape[1], 4000)] = True
    mask[300:310, :] = True  # a band across the box
    idx = np.flatnonzero(mask)
    marks = np.array(kinds, dtype=np.float32)[np.arange(idx.size) % len(kinds)]
    marked = depth.copy()
    marked.ravel()[idx] = marks
    return color, depth, marked, mask


def _vpg(color: np.ndarray, depth: np.ndarray) -> tuple:
    with np.errstate(invalid="ignore"):  # VPG's numpy warns on inf * 0, then drops the NaN points
        c, d = vpg_get_heightmap(
            color, depth.astype(np.float64), K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION
        )
    d[np.isnan(d)] = 0  # VPG's main loop
    return c, d.astype(np.float32)


@pytest.mark.parametrize(
    "kinds", [(np.inf,), (-np.inf,), (np.nan,), (np.inf, -np.inf, np.nan)], ids=["+inf", "-inf", "nan", "all"]
)
def test_rep117_markers_are_dropped_as_vpg_drops_them(kinds: tuple) -> None:
    color, _, marked, mask = _marked(kinds)
    removed = marked.copy()
    removed[mask] = 0.0  # the camera centre: above the workspace, dropped by VPG's z < zmax
    ref_c, ref_d = _vpg(color, removed)
    vpg_c, vpg_d = _vpg(color, marked)
    np.testing.assert_array_equal(vpg_d, ref_d)  # VPG itself: markers are "no point"
    np.testing.assert_array_equal(vpg_c, ref_c)
    c, d = from_rgbd(color, marked, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    np.testing.assert_array_equal(d, ref_d)
    np.testing.assert_array_equal(c, ref_c)
    assert np.isfinite(d).all()
    assert float(d[110, 110]) == pytest.approx(0.0501, abs=1e-6)  # the box is still there


def test_a_millimetre_image_with_markers_and_a_scale() -> None:
    """A float millimetre image with +-inf markers, given its depth_scale: the same heightmap as in metres."""
    color, depth, marked, _ = _marked((np.inf, -np.inf, np.nan))
    a = from_rgbd(
        color,
        marked.astype(np.float64) * 1000,
        K,
        POSE,
        DEFAULT_WORKSPACE,
        DEFAULT_RESOLUTION,
        depth_scale=0.001,
    )
    b = from_rgbd(color, marked, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-6)


def test_an_all_marker_frame_shows_no_scene_and_a_big_finite_depth_still_refused() -> None:
    color, depth = render()
    with pytest.raises(EmptyFrame, match="0 of 409,600 depth pixels have a reading"):
        from_rgbd(color, np.full_like(depth, np.inf), K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    with pytest.raises(EdgeqError, match="depth_scale 0.001") as e:  # the unit check sees finite values only
        far = depth * 1000
        far[0, 0] = np.inf
        from_rgbd(color, far, K, POSE, DEFAULT_WORKSPACE, DEFAULT_RESOLUTION)
    assert "\n" not in str(e.value)


def test_step_camera_keeps_its_frame_with_one_inf_pixel(onnx_path) -> None:  # type: ignore[no-untyped-def]
    from edgeq import Runtime

    color, depth = render(OFF_BOX, OFF_POSE)
    depth[0, 0] = np.inf
    depth[5, 7] = -np.inf
    rt = Runtime(onnx_path, backend="ort-fp32")
    a = rt.step_camera(color, depth, K, OFF_POSE, previous=None)
    rt.step(*hand_heightmap(OFF_CELLS), previous=None)
    assert_same_decision(a.key(), rt.last_q, CAMERA_Q_ERROR)
