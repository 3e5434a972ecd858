"""Camera frames from a ROS bag: ROS 1 ``.bag``, ROS 2 ``.db3`` or ``.mcap`` (file or bag folder).

Read with ``rosbags`` (no ROS install), never written. :class:`BagFrames` chooses the topics
(by name, or by type: the image topics' first messages say which carry colour and which depth;
more than one candidate is a one-line error listing the topics), pairs colour and depth by stamp
(:class:`~edgeq.robot.pairing.Pairer`), takes the intrinsics from the newest ``CameraInfo`` and
the camera pose from ``/tf_static`` + ``/tf`` (camera frame -> base frame at the depth stamp) or
from a fixed pose (``camera_pose.txt``). Iterating gives :class:`CameraFrame` items in stamp order;
``counts`` says what was skipped and why (unpaired, stamps going backwards, no camera info or no
transform yet). A bag that cannot be read (truncated, not a bag) ends in one line, as do images
of two sizes, an encoding not read here, ``K`` all zero, and a NaN or non-rigid transform.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import numpy as np

from ..errors import EdgeqError, first_line
from ..fileio import shown
from . import messages as m
from . import require
from .pairing import Pairer
from .tf import TfBuffer

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


@dataclass(frozen=True)
class CameraFrame:
    """One paired RGB-D frame: RGB uint8, depth float32 metres, 3x3 K, 4x4 camera-to-base pose."""

    index: int
    stamp_ns: int  # the depth message's header stamp
    color: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    pose: np.ndarray


def bag_error(path: Any, e: BaseException) -> EdgeqError:
    return EdgeqError(
        f"bag {shown(path)} cannot be read ({first_line(e)}); expected a complete ROS 1 .bag, "
        "ROS 2 .db3 / .mcap file or ROS 2 bag folder"
    )


def open_reader(path: Any) -> Any:
    """An open ``rosbags`` AnyReader on ``path`` (ROS 2 types of Humble where the bag has none)."""
    hl = require("rosbags.highlevel", "reading ROS bags")
    ts = require("rosbags.typesys", "reading ROS bags")
    p = Path(path)
    if not p.exists():
        raise EdgeqError(f"bag {shown(path)} does not exist")
    if p.is_file() and not p.name.lower().endswith(BAG_SUFFIXES):
        raise EdgeqError(
            f"bag {shown(path)} is not accepted; expected a file ending in {', '.join(BAG_SUFFIXES)}"
        )
    try:
        reader = hl.AnyReader([p], default_typestore=ts.get_typestore(ts.Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags raises its own errors, struct / sqlite / zstd ones on a torn file
        raise bag_error(path, e) from None
    return reader


def _listing(conns: List[Any]) -> str:
    return ", ".join(f"{c.topic} ({c.msgtype.replace('/msg/', '/')})" for c in conns) or "none"


def _pick(conns: List[Any], name: Optional[str], what: str, flag: str, all_conns: List[Any]) -> Any:
    if name is not None:
        hit = [c for c in all_conns if c.topic == name]
        if not hit:
            raise EdgeqError(f"{what} topic '{name}' is not in the bag; topics: {_listing(all_conns)}")
        return hit[0]
    if len(conns) == 1:
        return conns[0]
    if not conns:
        raise EdgeqError(f"the bag has no {what} topic; topics: {_listing(all_conns)}")
    raise EdgeqError(f"the bag has {len(conns)} {what} topics, give one with {flag}: {_listing(conns)}")


class BagFrames:
    """Paired camera frames of one bag (module docstring); iterate once."""

    def __init__(
        self,
        path: Any,
        color_topic: Optional[str] = None,
        depth_topic: Optional[str] = None,
        info_topic: Optional[str] = None,
        base_frame: str = "base_link",
        camera_frame: Optional[str] = None,
        pose: Optional[np.ndarray] = None,
        slop: float = 0.02,
        rectified: bool = False,
        queue_size: int = 30,
    ) -> None:
        self.path = Path(path)
        self.pairer = Pairer(slop, queue_size)  # checks slop and queue size before the bag opens
        self.reader = open_reader(path)
        self.base_frame, self.camera_frame, self.pose = base_frame, camera_frame, pose
        self.rectified = rectified
        self.tf = TfBuffer()
        self.counts: Dict[str, int] = {"no_camera_info": 0, "no_transform": 0}
        self._choose(color_topic, depth_topic, info_topic)

    # -- topics ---------------------------------------------------------------------------------
    def _first(self, conn: Any) -> Any:
        try:
            for c, _, raw in self.reader.messages(connections=[conn]):
                return self.reader.deserialize(raw, c.msgtype)
        except Exception as e:
            raise bag_error(self.path, e) from None
        return None

    def _choose(self, color: Optional[str], depth: Optional[str], info: Optional[str]) -> None:
        conns = list(self.reader.connections)
        # edgeq's own topics (a decisions bag read again) are never taken for the camera's
        images = [c for c in conns if c.msgtype in (IMAGE, COMPRESSED) and not c.topic.startswith("/edgeq/")]
        kinds = {}
        for c in images:
            if c.msgtype == COMPRESSED:
                kinds[c.topic] = "depth" if "compresseddepth" in c.topic.lower() else "color"
                continue
            first = self._first(c)
            enc = str(getattr(first, "encoding", ""))
            kinds[c.topic] = "depth" if enc in m.DEPTH_ENCODINGS else "color"  # unread: said when decoded
        self.color = _pick(
            [c for c in images if kinds[c.topic] == "color"], color, "colour", "--color-topic", conns
        )
        self.depth = _pick(
            [c for c in images if kinds[c.topic] == "depth"], depth, "depth", "--depth-topic", conns
        )
        infos = [c for c in conns if c.msgtype == INFO]
        near = [c for c in infos if c.topic.rsplit("/", 1)[0] == self.depth.topic.rsplit("/", 1)[0]]
        self.info = _pick(
            near if len(near) == 1 and info is None else infos, info, "camera info", "--info-topic", conns
        )
        self.tf_conns = [c for c in conns if c.msgtype == TF and c.topic in ("/tf", "/tf_static")]
        if self.pose is None and not self.tf_conns:
            raise EdgeqError(
                f"the bag has no /tf or /tf_static (topics: {_listing(conns)}); give a pose file"
            )

    def topics(self) -> Dict[str, str]:
        return {"color": self.color.topic, "depth": self.depth.topic, "info": self.info.topic}

    # -- frames ---------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[CameraFrame]:
        wanted = [self.color, self.depth, self.info] + self.tf_conns
        k = None
        index = 0
        try:
            stream = self.reader.messages(connections=wanted)
            for conn, _, raw in stream:
                msg = self.reader.deserialize(raw, conn.msgtype)
                if conn.msgtype == TF:
                    self.tf.add_message(msg, conn.topic == "/tf_static", conn.topic)
                elif conn is self.info or conn.topic == self.info.topic:
                    k, size = m.camera_matrix(msg, self.rectified), m.info_size(msg)
                else:
                    stream_name = "depth" if conn.topic == self.depth.topic else "color"
                    for pair in self.pairer.push(stream_name, m.stamp_ns(msg.header.stamp), msg):
                        frame = self._frame(pair, k, size if k is not None else None, index)
                        if frame is not None:
                            index += 1
                            yield frame
        except EdgeqError:
            raise
        except Exception as e:
            raise bag_error(self.path, e) from None
        for pair in self.pairer.finish():
            frame = self._frame(pair, k, size if k is not None else None, index)
            if frame is not None:
                index += 1
                yield frame

    def _frame(self, pair: Any, k: Optional[np.ndarray], size: Any, index: int) -> Optional[CameraFrame]:
        (_, cmsg), (stamp, dmsg) = pair
        if k is None:
            self.counts["no_camera_info"] += 1
            return None
        depth = m.depth_image(dmsg)
        color = m.color_image(cmsg)
        if color.shape[:2] != depth.shape:
            raise EdgeqError(
                f"colour {color.shape[1]}x{color.shape[0]} ({self.color.topic}) and depth "
                f"{depth.shape[1]}x{depth.shape[0]} ({self.depth.topic}) differ in size; expected depth "
                "registered to colour (a RealSense's aligned_depth_to_color)"
            )
        if size != (0, 0) and tuple(size) != depth.shape:
            raise EdgeqError(
                f"camera info {self.info.topic} is for {size[1]}x{size[0]} images; depth is "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )
        pose = self.pose
        if pose is None:
            source = self.camera_frame or m.frame_id(dmsg)
            if source is None:
                raise EdgeqError(
                    f"depth messages on {self.depth.topic} have no frame_id; name the camera frame"
                )
            pose = self.tf.lookup(source, self.base_frame, stamp)
            if pose is None:
                self.counts["no_transform"] += 1
                return None
        return CameraFrame(index, stamp, color, depth, k, pose)

    def skipped(self) -> Dict[str, int]:
        """Every frame not given, by reason (the pairer's counts with this reader's)."""
        out = {k: v for k, v in self.pairer.counts.items() if k != "pairs"}
        out.update(self.counts)
        return out

    def no_frame_error(self) -> EdgeqError:
        """Why a bag gave no frame at all, in one line."""
        c = self.skipped()
        if c["no_transform"]:
            source = self.camera_frame or "the depth frame_id"
            return EdgeqError(
                f"no transform from {source} to base frame '{self.base_frame}' in /tf or /tf_static "
                f"(frames there: {', '.join(self.tf.frames()) or 'none'}); name the frames or give a pose"
            )
        if c["no_camera_info"]:
            return EdgeqError(f"no camera info on {self.info.topic} before the images")
        return EdgeqError(
            f"no colour/depth pair within the slop in {shown(self.path)} (skipped: "
            + ", ".join(f"{k} {v}" for k, v in c.items() if v)
            + ")"
        )

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> BagFrames:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
