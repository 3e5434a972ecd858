"""edgeq.robot.messages on ROS 2 and ROS 1 message types built by rosbags, against hand-made bytes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from edgeq.errors import EdgeqError
from edgeq.robot import messages as m
from edgeq.robot.poses import read_depth_scale, read_pose

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
RNG = np.random.default_rng(5)
RGB = RNG.integers(0, 256, size=(3, 4, 3), dtype=np.uint8)


def _image(ts, encoding: str, rows: np.ndarray, width: int, big: int = 0):  # type: ignore[no-untyped-def]
    h = rows.shape[0]
    kw = {"seq": 0} if ts is ROS1 else {}
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=3, nanosec=7), frame_id="cam", **kw
    )
    return ts.types["sensor_msgs/msg/Image"](
        header=header,
        height=h,
        width=width,
        encoding=encoding,
        is_bigendian=big,
        step=rows.shape[1],
        data=np.ascontiguousarray(rows).ravel(),
    )


def _padded(px: np.ndarray, pad: int) -> np.ndarray:
    rows = px.reshape(px.shape[0], -1).view(np.uint8)
    return np.concatenate([rows, np.full((rows.shape[0], pad), 99, dtype=np.uint8)], axis=1)


@pytest.mark.parametrize("ts", [ROS2, ROS1], ids=["ros2", "ros1"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_colour_encodings_with_row_padding(ts, encoding: str) -> None:  # type: ignore[no-untyped-def]
    if encoding == "mono8":
        px, want = RGB[:, :, 0], np.repeat(RGB[:, :, :1], 3, axis=2)
    else:
        ordered = RGB if encoding.startswith("rgb") else RGB[:, :, ::-1]
        alpha = np.full((3, 4, 1), 7, dtype=np.uint8)
        px = np.concatenate([ordered, alpha], axis=2) if encoding.endswith("a8") else ordered
        want = RGB
    got = m.color_image(_image(ts, encoding, _padded(np.ascontiguousarray(px), 5), 4))
    np.testing.assert_array_equal(got, want)
    assert m.stamp_ns(_image(ts, encoding, _padded(px, 0), 4).header.stamp) == 3_000_000_007


@pytest.mark.parametrize("big", [0, 1])
def test_16uc1_millimetres_zero_is_no_reading(big: int) -> None:
    mm = np.array([[0, 1000, 65535], [1, 250, 0]], dtype=np.uint16)
    raw = mm.astype(">u2" if big else "<u2")
    got = m.depth_image(_image(ROS2, "16UC1", _padded(raw, 2), 3, big))
    want = np.array([[np.nan, 1.0, 65.535], [0.001, 0.25, np.nan]], dtype=np.float32)
    np.testing.assert_allclose(got, want, rtol=1e-7)  # one float32 product per pixel
    assert np.isnan(got).sum() == 2


def test_32fc1_metres_keeps_rep117_markers_and_honours_big_endian() -> None:
    v = np.array([[0.5, np.inf, -np.inf], [np.nan, 1.25, 0.0]], dtype=np.float32)
    for big in (0, 1):
        got = m.depth_image(_image(ROS2, "32FC1", _padded(v.astype(">f4" if big else "<f4"), 4), 3, big))
        np.testing.assert_array_equal(got, v)


def test_bad_images_are_one_line() -> None:
    cases = [
        (lambda: m.color_image(_image(ROS2, "yuv422", _padded(RGB, 0), 4)), "colour encoding 'yuv422'"),
        (lambda: m.depth_image(_image(ROS2, "rgb8", _padded(RGB, 0), 4)), "depth encoding 'rgb8'"),
        (lambda: m.color_image(_image(ROS2, "rgb8", _padded(RGB, 0)[:, :10], 4)), "step 10"),
        (lambda: m.color_image(_image(ROS2, "rgb8", _padded(RGB, 0), 5)), "step 12"),
    ]
    short = _image(ROS2, "rgb8", _padded(RGB, 0), 4)
    short.data = short.data[:-1]
    cases.append((lambda: m.color_image(short), "35 bytes"))
    for call, text in cases:
        with pytest.raises(EdgeqError) as e:
            call()
        assert text in str(e.value) and "\n" not in str(e.value)


def test_compressed_png_and_jpeg() -> None:
    img = np.zeros((16, 16, 3), dtype=np.uint8)
    img[4:12, 4:12] = (200, 40, 10)
    T = ROS2.types["sensor_msgs/msg/CompressedImage"]
    header = ROS2.types["std_msgs/msg/Header"](
        stamp=ROS2.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""
    )
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    got = m.color_image(
        T(header=header, format="rgb8; png compressed bgr8", data=np.frombuffer(png, np.uint8))
    )
    np.testing.assert_array_equal(got, img)  # PNG is lossless
    ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    got = m.color_image(T(header=header, format="jpeg", data=np.frombuffer(jpg, np.uint8)))
    # JPEG subsamples chroma at the block's edges; inside it, quality 100 is within a few levels, in RGB order
    assert np.abs(got[6:10, 6:10].astype(int) - (200, 40, 10)).max() <= 8 and got.shape == img.shape
    with pytest.raises(EdgeqError, match="compressedDepth"):
        m.color_image(
            T(header=header, format="16UC1; compressedDepth png", data=np.frombuffer(png, np.uint8))
        )


def _info(ts, k, d=(), model="plumb_bob", p=None):  # type: ignore[no-untyped-def]
    names = ("D", "K", "R", "P") if ts is ROS1 else ("d", "k", "r", "p")
    pp = np.zeros(12) if p is None else np.asarray(p, dtype=np.float64)
    kw = {"seq": 0} if ts is ROS1 else {}
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="c", **kw
    )
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    vals = (np.asarray(d, dtype=np.float64), np.asarray(k, dtype=np.float64).ravel(), np.eye(3).ravel(), pp)
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=header,
        height=4,
        width=3,
        distortion_model=model,
        binning_x=0,
        binning_y=0,
        roi=roi,
        **dict(zip(names, vals)),
    )


@pytest.mark.parametrize("ts", [ROS2, ROS1], ids=["ros2", "ros1"])
def test_camera_info(ts) -> None:  # type: ignore[no-untyped-def]
    k = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    np.testing.assert_array_equal(m.camera_matrix(_info(ts, k, (0.0,) * 5)), k)
    np.testing.assert_array_equal(m.camera_matrix(_info(ts, k, ())), k)
    with pytest.raises(EdgeqError, match="uncalibrated"):
        m.camera_matrix(_info(ts, np.zeros((3, 3))))
    for model in ("plumb_bob", "rational_polynomial", "equidistant"):
        with pytest.raises(EdgeqError, match=f"distortion '{model}'.*not undone"):
            m.camera_matrix(_info(ts, k, (0.1, -0.02, 0, 0, 0), model))
    p = [500.0, 0, 300, 0, 0, 505.0, 200, 0, 0, 0, 1, 0]
    got = m.camera_matrix(_info(ts, k, (0.1, 0, 0, 0, 0), p=p), rectified=True)
    np.testing.assert_array_equal(got, [[500, 0, 300], [0, 505, 200], [0, 0, 1]])


def test_transforms() -> None:
    g = ROS2.types
    s = math.sqrt(0.5)

    def tf(q, t=(1.0, 2.0, 3.0)):  # type: ignore[no-untyped-def]
        return g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    got = m.transform_matrix(tf((0.0, 0.0, s, s)))  # 90 degrees about z
    want = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(got, want, atol=1e-12)
    for q, text in (((0, 0, 0, 1.2), "norm 1.2"), ((0, 0, 0, 0), "norm 0"), ((np.nan, 0, 0, 1), "finite")):
        with pytest.raises(EdgeqError, match=text):
            m.transform_matrix(tf(q))
    with pytest.raises(EdgeqError, match="finite"):
        m.transform_matrix(tf((0, 0, 0, 1), (np.nan, 0, 0)))
    assert m.yaw_quaternion(90.0) == pytest.approx((0, 0, s, s))


def test_pose_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pose = np.array([[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1.0]])
    f = tmp_path / "camera_pose.txt"
    f.write_text("\n".join(" ".join(f"{v:.6e}" for v in row) for row in pose) + "\n")
    np.testing.assert_array_equal(read_pose(f), pose)
    mirror = pose.copy()
    mirror[:3, 0] *= -1
    f.write_text(" ".join(str(v) for v in mirror.ravel()))
    with pytest.raises(EdgeqError, match="reflection"):
        read_pose(f)
    f.write_text("1 2 3")
    with pytest.raises(EdgeqError, match="3 numbers; expected 16"):
        read_pose(f)
    s = tmp_path / "camera_depth_scale.txt"
    s.write_text("1.0123\n")
    assert read_depth_scale(s) == 1.0123
    s.write_text("-1")
    with pytest.raises(EdgeqError, match="one number in"):
        read_depth_scale(s)
