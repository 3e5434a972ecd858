"""Camera frames of the simulator's tabletops, and ROS bags of them written with rosbags itself.

The scenes are :func:`edgeq.data.synth.render_scene` heightmaps (the simulator's blocks and
colours). :func:`camera_frames` looks at each from a pinhole camera ``HEIGHT`` m above the
workspace centre, optical axis straight down (camera-to-base rotation ``diag(1, -1, -1)``): per
pixel the ray is marched to the heightmap surface (fixed-point iterations on the depth), the
colour is that cell's, and 0.5 mm of depth noise breaks the exact ties of flat block tops.
:func:`write_bag` writes them as a ROS 1 ``.bag``, a ROS 2 ``.db3`` or ``.mcap`` with rosbags'
own writers and the byte layout of the ROS message definitions (independent of edgeq's
decoding): the camera pose on ``/tf_static`` as base_link -> camera_link -> the optical frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from edgeq.data.synth import render_scene
from edgeq.runtime.spec import DEFAULT_RESOLUTION, DEFAULT_WORKSPACE

W, H, F = 320, 240, 330.0
HEIGHT = 0.6
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
CENTRE = (-0.5, 0.0)  # the workspace centre (VPG's default workspace)
POSE = np.eye(4)
POSE[:3, :3] = np.diag([1.0, -1.0, -1.0])
POSE[:3, 3] = (CENTRE[0], CENTRE[1], HEIGHT)
#: camera_link -> optical frame (REP 103: optical z forward, x right, y down)
OPTICAL = np.eye(4)
OPTICAL[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
LINK = POSE @ np.linalg.inv(OPTICAL)  # base_link -> camera_link
PERIOD_NS = 33_333_333  # 30 Hz
START_NS = 1_700_000_000 * 1_000_000_000


def camera_frames(n: int, seed: int = 0) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``n`` (colour uint8 (H, W, 3) RGB, depth float32 (H, W) metres) frames of random tabletops."""
    rng = np.random.default_rng(seed)
    (x0, _), (y0, _), _ = DEFAULT_WORKSPACE
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rx, ry = (u - K[0, 2]) / F, (v - K[1, 2]) / F
    out = []
    for _ in range(n):
        chm, dhm = render_scene(rng, int(rng.integers(3, 8)))
        rows, cols = dhm.shape
        d = np.full((H, W), HEIGHT)
        for _ in range(8):  # march the ray to the surface: d = HEIGHT - h(point at depth d)
            x, y = CENTRE[0] + rx * d, CENTRE[1] - ry * d
            c = np.floor((x - x0) / DEFAULT_RESOLUTION).astype(int)
            r = np.floor((y - y0) / DEFAULT_RESOLUTION).astype(int)
            inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            h = np.where(inside, dhm[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], 0.0)
            d = HEIGHT - h
        color = np.where(inside[..., None], chm[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], 90)
        depth = d + rng.normal(0.0, 0.0005, size=d.shape)
        out.append((color.astype(np.uint8), depth.astype(np.float32)))
    return out


def quaternion(m: np.ndarray) -> Tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    r = m[:3, :3]
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        return ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    q[3] = (r[k, j] - r[j, k]) / s
    return tuple(q)  # type: ignore[return-value]


def _time(ts: Any, ns: int) -> Any:
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(ts: Any, ros1: bool, ns: int, frame: str) -> Any:
    kw = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, ns), frame_id=frame, **kw)


def _image(
    ts: Any,
    ros1: bool,
    ns: int,
    frame: str,
    array: np.ndarray,
    encoding: str,
    pad: int = 0,
    bigendian: bool = False,
) -> Any:
    a = np.ascontiguousarray(array)
    if bigendian:
        a = a.astype(a.dtype.newbyteorder(">"))
    h, w = a.shape[:2]
    rows = a.reshape(h, -1).view(np.uint8)
    if pad:
        rows = np.concatenate([rows, np.full((h, pad), 7, dtype=np.uint8)], axis=1)
    return ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, ros1, ns, frame),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=rows.shape[1],
        data=np.ascontiguousarray(rows).ravel(),
    )


def _info(ts: Any, ros1: bool, ns: int, frame: str, k: np.ndarray, d: Sequence[float] = ()) -> Any:
    T = ts.types["sensor_msgs/msg/CameraInfo"]
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    p = np.zeros((3, 4))
    p[:, :3] = k
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
    vals = (
        np.asarray(d, dtype=np.float64),
        np.asarray(k, dtype=np.float64).ravel(),
        np.eye(3).ravel(),
        p.ravel(),
    )
    return T(
        header=_header(ts, ros1, ns, frame),
        height=H,
        width=W,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **dict(zip(names, vals)),
    )


def _tf(ts: Any, ros1: bool, ns: int, parent: str, child: str, m: np.ndarray) -> Any:
    g = ts.types
    qx, qy, qz, qw = quaternion(m) if m.shape == (4, 4) else m[3:]
    t = m[:3, 3] if m.shape == (4, 4) else m[:3]
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, ros1, ns, parent),
        child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=g["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz), w=float(qw)),
        ),
    )


def write_bag(
    path: Path,
    frames: Sequence[Tuple[np.ndarray, np.ndarray]],
    depth_encoding: str = "32FC1",
    color_encoding: str = "rgb8",
    options: Optional[Dict[str, Any]] = None,
) -> Path:
    """A bag at ``path`` (``.bag``: ROS 1; ``.db3`` / ``.mcap``: a ROS 2 bag folder of that storage,
    the path returned is the storage file inside it) of ``frames`` at 30 Hz.

    ``options``: ``pad`` (row padding bytes), ``bigendian``, ``k`` (CameraInfo K), ``d`` (D),
    ``tf`` (list of (ns, parent, child, 4x4 or (x, y, z, qx, qy, qz, qw)) on /tf, replacing the
    static chain), ``no_depth``, ``stamps`` (depth stamps, ns), ``color_offset_ns``, ``extra_color``.
    """
    from rosbags.typesys import Stores, get_typestore

    o = dict(options or {})
    ros1 = path.suffix == ".bag"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        from rosbags.typesys import get_types_from_msg

        ts.register(
            get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
        )
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, ser, target = Writer(path), ts.serialize_ros1, path
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        folder = path.with_suffix("")
        plugin = StoragePlugin.MCAP if path.suffix == ".mcap" else StoragePlugin.SQLITE3
        writer, ser, target = (
            Writer(folder, version=9, storage_plugin=plugin),
            ts.serialize_cdr,
            folder / f"{folder.name}{path.suffix}",
        )
    optical = "camera_color_optical_frame"
    with writer:

        def conn(topic: str, typ: str) -> Any:
            return writer.add_connection(topic, typ, typestore=ts)

        cc = conn("/camera/color/image_raw", "sensor_msgs/msg/Image")
        dc = (
            None
            if o.get("no_depth")
            else conn("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image")
        )
        ic = conn("/camera/aligned_depth_to_color/camera_info", "sensor_msgs/msg/CameraInfo")
        ec = conn("/camera/infra1/image_rect_raw", "sensor_msgs/msg/Image") if o.get("extra_color") else None
        tm = ts.types["tf2_msgs/msg/TFMessage"]
        if "tf" in o:
            tfc = conn("/tf", "tf2_msgs/msg/TFMessage")
            for ns, parent, child, mat in o["tf"]:
                writer.write(
                    tfc,
                    ns,
                    ser(tm(transforms=[_tf(ts, ros1, ns, parent, child, np.asarray(mat))]), tm.__msgtype__),
                )
        else:
            sc = conn("/tf_static", "tf2_msgs/msg/TFMessage")
            static = tm(
                transforms=[
                    _tf(ts, ros1, START_NS, "base_link", "camera_link", LINK),
                    _tf(ts, ros1, START_NS, "camera_link", optical, OPTICAL),
                ]
            )
            writer.write(sc, START_NS, ser(static, tm.__msgtype__))
        stamps = o.get("stamps") or [START_NS + i * PERIOD_NS for i in range(len(frames))]
        for i, ((color, depth), ns) in enumerate(zip(frames, stamps)):
            log = START_NS + i * PERIOD_NS + 1000
            writer.write(
                ic,
                log,
                ser(
                    _info(ts, ros1, ns, optical, o.get("k", K), o.get("d", ())), "sensor_msgs/msg/CameraInfo"
                ),
            )
            cns = ns + int(o.get("color_offset_ns", 0))
            if color_encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):
                px = (
                    color
                    if color_encoding == "rgb8"
                    else color[:, :, ::-1]
                    if color_encoding == "bgr8"
                    else None
                )
                if px is None:
                    alpha = np.full(color.shape[:2] + (1,), 255, dtype=np.uint8)
                    px = np.concatenate(
                        [color if color_encoding == "rgba8" else color[:, :, ::-1], alpha], axis=2
                    )
                cmsg = _image(ts, ros1, cns, optical, px, color_encoding, o.get("pad", 0))
            else:
                cmsg = _image(ts, ros1, cns, optical, color[:, :, 0], color_encoding)
            writer.write(cc, log + 10, ser(cmsg, "sensor_msgs/msg/Image"))
            if ec is not None:
                writer.write(ec, log + 15, ser(cmsg, "sensor_msgs/msg/Image"))
            if dc is not None:
                if depth_encoding == "16UC1":
                    mm = np.where(np.isfinite(depth), np.rint(depth * 1000.0), 0).astype(np.uint16)
                    dmsg = _image(
                        ts, ros1, ns, optical, mm, "16UC1", o.get("pad", 0), o.get("bigendian", False)
                    )
                else:
                    dmsg = _image(
                        ts,
                        ros1,
                        ns,
                        optical,
                        depth.astype(np.float32),
                        depth_encoding,
                        o.get("pad", 0),
                        o.get("bigendian", False),
                    )
                writer.write(dc, log + 20, ser(dmsg, "sensor_msgs/msg/Image"))
    return target
