"""VPG's heightmap PNGs (logger.py: BGR colour, uint16 depth = round(m * 100000)), hand-worked values."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edgeq.data.vpg_format import quantize_depth, read_pair, write_state
from edgeq.errors import EdgeqError


def test_files_are_what_vpgs_logger_writes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    color = np.zeros((2, 3, 3), np.uint8)
    color[0, 0] = (255, 0, 0)  # pure red in RGB
    depth = np.array([[0.0, 0.0123456, 0.1], [0.65535, 0.7, -0.01]], np.float32)
    write_state(tmp_path / "data", 12, color, depth)
    bgr = cv2.imread(str(tmp_path / "data" / "color-heightmaps" / "000012.0.color.png"), cv2.IMREAD_UNCHANGED)
    raw = cv2.imread(str(tmp_path / "data" / "depth-heightmaps" / "000012.0.depth.png"), cv2.IMREAD_UNCHANGED)
    assert tuple(bgr[0, 0]) == (0, 0, 255)  # stored as BGR, as cv2.imwrite in VPG
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 1235, 10000], [65535, 65535, 0]]
    c, d = read_pair(
        tmp_path / "data" / "color-heightmaps" / "000012.0.color.png",
        tmp_path / "data" / "depth-heightmaps" / "000012.0.depth.png",
    )
    assert np.array_equal(c, color) and d.dtype == np.float32
    assert d[0, 1] == pytest.approx(0.01235, abs=1e-9) and d[1, 1] == pytest.approx(0.65535, abs=1e-9)
    np.testing.assert_array_equal(d, quantize_depth(depth))  # what the trainer acts on


def test_a_colour_png_as_depth_is_refused_with_its_name(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((4, 4, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(EdgeqError, match="d.png' is uint8 with shape .*expected a 1-channel uint16 PNG"):
        read_pair(tmp_path / "c.png", tmp_path / "d.png")
