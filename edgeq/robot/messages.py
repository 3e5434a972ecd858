"""ROS messages <-> numpy: the one conversion every source and sink of ``edgeq.robot`` uses.

A message is read by its field names, so the same function takes a ``rospy`` message (ROS 1:
``K``, ``D``, ``P``, stamps with ``secs`` / ``nsecs``, ``data`` as ``bytes``) and a ``rosbags``
message of ROS 1 or ROS 2 (``k``, ``d``, ``p``, stamps with ``sec`` / ``nanosec``, ``data`` as a
numpy array).

- ``sensor_msgs/Image`` colour (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``) -> uint8
  RGB ``(H, W, 3)``; depth ``16UC1`` / ``mono16`` (millimetres, 0 = no reading -> NaN) and
  ``32FC1`` (metres; REP 117's +Inf / -Inf / NaN kept: the heightmap drops them) -> float32
  metres. ``step`` (bytes per row) may exceed ``width`` x pixel size (padding is cut off);
  ``is_bigendian`` is honoured; ``data`` must hold exactly ``step * height`` bytes.
- ``sensor_msgs/CompressedImage`` (``jpeg`` / ``png``) colour -> RGB through OpenCV.
- ``sensor_msgs/CameraInfo`` -> the 3x3 pinhole matrix ``K``. edgeq does not undistort: a
  nonzero ``D`` is refused (whatever ``distortion_model``) unless the images are rectified
  (``rectified=True``: the intrinsics are then ``P``'s left 3x3, as ``image_proc`` publishes
  ``image_rect`` with them).
- ``geometry_msgs/Transform(Stamped)`` -> 4x4 (REP 103: metres, quaternion x y z w); NaN and a
  quaternion whose norm is not 1 (a scaled, non-rigid rotation) are refused, never normalised
  silently.
- The other way, the fields of the messages edgeq writes: an Image of a heightmap or Q map
  (:func:`image_fields`) and a pose's quaternion from the action's angle (:func:`yaw_quaternion`).

Every refusal is one :class:`~edgeq.errors.EdgeqError` line naming the value and what is accepted.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ..errors import EdgeqError

#: colour encodings: channels, and the index order that makes RGB
COLOR_ENCODINGS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)),
                   "bgra8": (4, (2, 1, 0)), "mono8": (1, (0, 0, 0))}  # fmt: skip
#: depth encodings: numpy dtype (little-endian) and metres per unit
DEPTH_ENCODINGS = {"16UC1": ("<u2", 0.001), "mono16": ("<u2", 0.001), "32FC1": ("<f4", 1.0)}
#: quaternion norms within this of 1 are rotations (float32 messages round at ~1e-7)
QUAT_TOL = 1e-3
MAX_PIXELS = 1 << 26  # 64 Mpx: a header that claims more is refused before any allocation


def stamp_ns(stamp: Any) -> int:
    """A ROS time (``sec``/``nanosec`` of ROS 2 and rosbags, ``secs``/``nsecs`` of rospy) in ns."""
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = getattr(stamp, "secs", None)
    nsec = getattr(stamp, "nanosec", None)
    if nsec is None:
        nsec = getattr(stamp, "nsecs", None)
    if sec is None or nsec is None:
        raise EdgeqError(f"message stamp {type(stamp).__name__} is not a ROS time (sec, nanosec)")
    return int(sec) * 1_000_000_000 + int(nsec)


def _field(msg: Any, *names: str) -> Any:
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise EdgeqError(f"{type(msg).__name__} has no field {' / '.join(names)}")


def _buffer(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).ravel()
    return np.frombuffer(bytes(data) if isinstance(data, (list, tuple)) else data, dtype=np.uint8)


def _rows(msg: Any, pixel_bytes: int, what: str) -> np.ndarray:
    """The image's bytes as ``(H, W * pixel_bytes)``, row padding cut off; checked against the header."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0 or h * w > MAX_PIXELS:
        raise EdgeqError(f"{what} image {w}x{h} is not accepted; expected 1 .. {MAX_PIXELS} pixels")
    if step < w * pixel_bytes:
        raise EdgeqError(
            f"{what} image step {step} is not accepted; expected >= width {w} x {pixel_bytes} bytes"
        )
    buf = _buffer(msg.data)
    if buf.size != step * h:
        raise EdgeqError(
            f"{what} image data has {buf.size} bytes; its header says step {step} x height {h} = {step * h}"
        )
    return buf.reshape(h, step)[:, : w * pixel_bytes]


def color_image(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` (or ``CompressedImage``) colour -> uint8 RGB ``(H, W, 3)``, contiguous."""
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        return compressed_color(msg)
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise EdgeqError(
            f"colour encoding '{enc}' is not accepted; expected one of {', '.join(COLOR_ENCODINGS)}"
        )
    channels, order = COLOR_ENCODINGS[enc]
    rows = _rows(msg, channels, "colour")
    px = rows.reshape(rows.shape[0], -1, channels)
    # slices for the orders that have one (a strided copy), an index list for mono8
    pick = {(0, 1, 2): slice(0, 3), (2, 1, 0): slice(2, None, -1)}.get(order, list(order))
    return px[:, :, pick].copy(order="C")


def compressed_color(msg: Any) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (JPEG or PNG) -> uint8 RGB ``(H, W, 3)`` (OpenCV decodes)."""
    import cv2

    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise EdgeqError(
            f"compressed image format '{msg.format}' is not accepted; expected a jpeg or png colour image"
        )
    bgr = cv2.imdecode(_buffer(msg.data), cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3:
        raise EdgeqError(f"compressed image ({msg.format}, {len(msg.data)} bytes) cannot be decoded")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def depth_image(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` depth -> float32 metres ``(H, W)``; no reading is NaN (REP 117 kept)."""
    if not hasattr(msg, "encoding"):
        raise EdgeqError(
            f"depth topic carries {type(msg).__name__}; expected a sensor_msgs/Image (16UC1 or 32FC1)"
        )
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise EdgeqError(
            f"depth encoding '{enc}' is not accepted; expected one of {', '.join(DEPTH_ENCODINGS)}"
        )
    code, scale = DEPTH_ENCODINGS[enc]
    dtype = np.dtype(code).newbyteorder(">" if int(msg.is_bigendian) else "<")
    rows = _rows(msg, dtype.itemsize, "depth")
    raw = np.ascontiguousarray(rows).view(dtype).astype(np.float32)
    if code == "<u2":
        raw[raw == 0] = np.nan  # 16UC1: 0 = no reading
        raw *= np.float32(scale)
    return raw


def camera_matrix(info: Any, rectified: bool = False) -> np.ndarray:
    """``sensor_msgs/CameraInfo`` -> float64 3x3 ``K`` (``rectified``: ``P``'s left 3x3); see module doc."""
    k = np.asarray(_field(info, "k", "K"), dtype=np.float64).ravel()
    if rectified:
        p = np.asarray(_field(info, "p", "P"), dtype=np.float64).ravel()
        if p.size != 12:
            raise EdgeqError(f"CameraInfo P has {p.size} values; expected 12 (3x4)")
        k = p.reshape(3, 4)[:, :3].ravel()
    if k.size != 9:
        raise EdgeqError(f"CameraInfo K has {k.size} values; expected 9 (3x3 row-major)")
    m = k.reshape(3, 3)
    which = "P" if rectified else "K"
    if not np.isfinite(m).all() or m[0, 0] <= 0 or m[1, 1] <= 0 or m[2, 2] != 1:
        raise EdgeqError(
            f"CameraInfo {which} {np.round(m, 4).tolist()} is not accepted (an uncalibrated camera "
            "publishes zeros); expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
        )
    if not rectified:
        d = np.asarray(_field(info, "d", "D"), dtype=np.float64).ravel()
        if d.size and (not np.isfinite(d).all() or np.any(d != 0)):
            model = str(_field(info, "distortion_model"))
            raise EdgeqError(
                f"CameraInfo distortion '{model}' D={np.round(d, 5).tolist()} is not undone by edgeq; "
                "give the rectified image topic (image_proc's image_rect) with rectified=True (its P), "
                "or a camera whose D is zero"
            )
    return m


def info_size(info: Any) -> Tuple[int, int]:
    """(height, width) a CameraInfo states (0, 0 when it states none)."""
    return int(info.height), int(info.width)


def transform_matrix(tf: Any, what: str = "transform") -> np.ndarray:
    """``geometry_msgs/Transform`` or ``TransformStamped`` -> float64 4x4 (child -> parent frame)."""
    t = getattr(tf, "transform", tf)
    v = np.array([t.translation.x, t.translation.y, t.translation.z], dtype=np.float64)
    q = np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w], dtype=np.float64)
    return pose_matrix(v, q, what)


def pose_matrix(translation: Any, quaternion: Any, what: str = "transform") -> np.ndarray:
    """(x, y, z) and a unit quaternion (x, y, z, w) -> float64 4x4; NaN and non-unit refused."""
    v = np.asarray(translation, dtype=np.float64)
    q = np.asarray(quaternion, dtype=np.float64)
    if not (np.isfinite(v).all() and np.isfinite(q).all()):
        raise EdgeqError(
            f"{what} translation {v.tolist()} rotation {q.tolist()} is not accepted; expected finite numbers"
        )
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_TOL:
        raise EdgeqError(
            f"{what} rotation quaternion {np.round(q, 6).tolist()} has norm {n:.6g}; a rotation has norm 1 "
            f"(within {QUAT_TOL:g}): the transform is not rigid"
        )
    x, y, z, w = q / n
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = v
    return m


def yaw_quaternion(angle_deg: float) -> Tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``angle_deg`` about the base frame's z (an action's angle)."""
    half = math.radians(float(angle_deg)) / 2.0
    return (0.0, 0.0, math.sin(half), math.cos(half))


def image_fields(array: np.ndarray) -> Dict[str, Any]:
    """The ``sensor_msgs/Image`` fields of uint8 RGB ``(H, W, 3)`` (``rgb8``) or float32 ``(H, W)``
    (``32FC1``), little-endian, no row padding; ``data`` as a contiguous uint8 array."""
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        enc = "rgb8"
    elif a.ndim == 2:
        enc, a = "32FC1", a.astype("<f4")
    else:
        raise EdgeqError(f"image {a.dtype} {a.shape} has no ROS encoding here; expected RGB uint8 or (H, W)")
    a = np.ascontiguousarray(a)
    h, w = a.shape[:2]
    return {
        "height": h,
        "width": w,
        "encoding": enc,
        "is_bigendian": 0,
        "step": a.nbytes // h,
        "data": a.view(np.uint8).ravel(),
    }


def frame_id(msg: Any) -> Optional[str]:
    """The ``header.frame_id`` of a stamped message ('' -> None)."""
    header = getattr(msg, "header", None)
    name = getattr(header, "frame_id", "") if header is not None else ""
    return str(name).lstrip("/") or None
