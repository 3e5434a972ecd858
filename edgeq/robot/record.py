"""What the loop saw and decided, as ROS messages: an MCAP recording, or a ROS bag beside the input.

Per decision, stamped with the input's depth stamp (header and log time alike), in the base frame:

- ``/edgeq/heightmap/color`` (``sensor_msgs/Image`` rgb8) and ``/edgeq/heightmap/depth`` (32FC1,
  metres above the workspace floor): the heightmap the decision was made on;
- ``/edgeq/q/push`` and ``/edgeq/q/grasp`` (32FC1): per primitive, the best Q over rotations of
  the coarse maps (heightmap frame, the network's output grid);
- ``/edgeq/action`` (``geometry_msgs/PoseStamped``): where the gripper goes, yawed by the action's
  angle; ``/edgeq/marker`` (``visualization_msgs/Marker``, an arrow: green grasp, blue push);
- ``/edgeq/q`` (``std_msgs/Float32``) and ``/edgeq/decision`` (``std_msgs/String``, JSON: primitive,
  rotation, pixel, angle, Q, position, the mode that decided, the input stamp).

:class:`McapRecorder` writes them with the ``mcap`` writer as ROS 2 messages (``ros2msg`` schemas,
CDR): the schema names Foxglove shows as images, poses and markers. :func:`write_decisions_bag`
writes a new bag in the input's format (ROS 1 ``.bag``; ROS 2 bag folder with the input's storage,
sqlite3 or mcap) holding every input message and the decisions; never the input itself. Both
write beside the target and rename at the end (:func:`edgeq.fileio.atomic_path`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Dict, Iterator, List, Tuple

import numpy as np

from ..errors import EdgeqError
from ..fileio import atomic_path, fsync_dir, shown, temp_name
from . import messages as m
from . import require

TOPICS = {
    "/edgeq/heightmap/color": "sensor_msgs/msg/Image",
    "/edgeq/heightmap/depth": "sensor_msgs/msg/Image",
    "/edgeq/q/push": "sensor_msgs/msg/Image",
    "/edgeq/q/grasp": "sensor_msgs/msg/Image",
    "/edgeq/action": "geometry_msgs/msg/PoseStamped",
    "/edgeq/marker": "visualization_msgs/msg/Marker",
    "/edgeq/q": "std_msgs/msg/Float32",
    "/edgeq/decision": "std_msgs/msg/String",
}
_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "float32": np.float32,
    "float64": np.float64,
    "int8": np.int8,
    "int16": np.int16,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "uint16": np.uint16,
    "uint32": np.uint32,
    "uint64": np.uint64,
}


def build(ts: Any, name: str, **values: Any) -> Any:
    """A message of type ``name`` from typestore ``ts``: ``values`` given, every other field its
    default (0, '', empty), so one builder serves every ROS distribution's field list."""
    fields = {}
    for fname, (kind, spec) in ts.fielddefs[name][1]:
        if fname in values:
            fields[fname] = values[fname]
        elif kind == 1:  # base type
            fields[fname] = (
                "" if spec[0] == "string" else False if spec[0] == "bool" else _DTYPES[spec[0]](0).item()
            )
        elif kind == 2:  # nested message
            fields[fname] = build(ts, spec)
        else:  # 3: fixed array, 4: sequence
            sub, n = spec
            count = n if kind == 3 else 0
            if sub[0] == 1 and sub[1][0] != "string":
                fields[fname] = np.zeros(count, dtype=_DTYPES[sub[1][0]])
            else:
                fields[fname] = [build(ts, sub[1]) if sub[0] == 2 else "" for _ in range(count)]
    return ts.types[name](**fields)


def _header(ts: Any, stamp_ns: int, frame: str) -> Any:
    time = build(
        ts, "builtin_interfaces/msg/Time", sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    return build(ts, "std_msgs/msg/Header", stamp=time, frame_id=frame)


def _image(ts: Any, header: Any, array: np.ndarray) -> Any:
    return build(ts, "sensor_msgs/msg/Image", header=header, **m.image_fields(array))


def decision_messages(ts: Any, rec: Dict[str, Any], base_frame: str) -> List[Tuple[str, Any]]:
    """(topic, message) of one decision record (``edgeq.robot.replay``'s, with heightmap and maps)."""
    header = _header(ts, int(rec["stamp_ns"]), base_frame)
    out: List[Tuple[str, Any]] = []
    hm = rec.get("heightmap")
    if hm is not None:
        out += [
            ("/edgeq/heightmap/color", _image(ts, header, hm[0])),
            ("/edgeq/heightmap/depth", _image(ts, header, hm[1])),
        ]
    q = rec.get("q_maps")
    if q is not None:
        out += [("/edgeq/q/push", _image(ts, header, q[0])), ("/edgeq/q/grasp", _image(ts, header, q[1]))]
    x, y, z = (float(v) for v in rec["position"])
    qx, qy, qz, qw = m.yaw_quaternion(rec["angle_deg"])
    pose = build(
        ts,
        "geometry_msgs/msg/Pose",
        position=build(ts, "geometry_msgs/msg/Point", x=x, y=y, z=z),
        orientation=build(ts, "geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
    )
    grasp = rec["primitive"] == "grasp"
    marker = build(
        ts,
        "visualization_msgs/msg/Marker",
        header=header,
        ns="edgeq",
        type=0,  # ARROW
        action=0,  # ADD
        pose=pose,
        scale=build(ts, "geometry_msgs/msg/Vector3", x=0.1, y=0.01, z=0.01),
        color=build(
            ts, "std_msgs/msg/ColorRGBA", r=0.0, g=1.0 if grasp else 0.0, b=0.0 if grasp else 1.0, a=1.0
        ),
    )
    text = json.dumps(
        {
            k: rec[k]
            for k in ("primitive", "rotation", "pixel", "angle_deg", "q", "position", "mode", "stamp_ns")
        }
    )
    out += [
        ("/edgeq/action", build(ts, "geometry_msgs/msg/PoseStamped", header=header, pose=pose)),
        ("/edgeq/marker", marker),
        ("/edgeq/q", build(ts, "std_msgs/msg/Float32", data=float(rec["q"]))),
        ("/edgeq/decision", build(ts, "std_msgs/msg/String", data=text)),
    ]
    return out


def _typestore(ros1: bool = False) -> Any:
    t = require("rosbags.typesys", "writing ROS messages")
    return t.get_typestore(t.Stores.ROS1_NOETIC if ros1 else t.Stores.ROS2_HUMBLE)


class McapRecorder:
    """An MCAP file of ROS 2 messages (module docstring); a context manager: renamed into place
    on a clean exit, removed on an error."""

    def __init__(self, path: Any, base_frame: str = "base_link") -> None:
        if not str(path).lower().endswith(".mcap"):
            raise EdgeqError(f"recording {shown(path)} must end in .mcap")
        self.path, self.base_frame = Path(path), base_frame
        self.ts = _typestore()
        self._stack = contextlib.ExitStack()
        self.count = 0

    def __enter__(self) -> McapRecorder:
        writer_mod = require("mcap.writer", "writing MCAP recordings")
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._file = self._stack.enter_context(open(tmp, "wb"))
        self.writer = writer_mod.Writer(self._file)
        self.writer.start(profile="ros2", library="edgeq")
        self.channels: Dict[str, int] = {}
        for topic, name in TOPICS.items():
            text, _ = self.ts.generate_msgdef(name, ros_version=2)
            schema = self.writer.register_schema(name=name, encoding="ros2msg", data=text.encode())
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=schema
            )
        return self

    def write(self, rec: Dict[str, Any]) -> None:
        stamp = int(rec["stamp_ns"])
        for topic, msg in decision_messages(self.ts, rec, self.base_frame):
            data = self.ts.serialize_cdr(msg, TOPICS[topic])
            self.writer.add_message(
                self.channels[topic], log_time=stamp, data=bytes(data), publish_time=stamp
            )
        self.count += 1

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.writer.finish()
        self._stack.__exit__(exc_type, *exc)


@contextlib.contextmanager
def _new_bag_path(dest: Path, folder: bool) -> Iterator[Path]:
    """A path the rosbags writer creates (it never writes over one), renamed onto ``dest`` at the end."""
    if not folder:
        with atomic_path(dest) as tmp:
            inner = temp_name(dest)
            try:
                yield inner
                os.replace(inner, tmp)
            finally:
                with contextlib.suppress(OSError):
                    inner.unlink()
        return
    if dest.exists():
        raise EdgeqError(
            f"decisions bag folder {shown(dest)} exists; ROS 2 bags are folders: give a new name"
        )
    tmp = temp_name(dest)
    try:
        yield tmp
        os.rename(tmp, dest)
        fsync_dir(dest.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_decisions_bag(
    source: Any, dest: Any, records: List[Dict[str, Any]], base_frame: str = "base_link"
) -> Path:
    """A new bag at ``dest``: every message of bag ``source`` and the decision topics, in its format."""
    from .bag import bag_error, open_reader

    src, dest = Path(source), Path(dest)
    if dest.exists() and os.path.samefile(dest, src) or dest.resolve() == src.resolve():
        raise EdgeqError(
            f"decisions bag {shown(dest)} is the input bag; edgeq never writes over a file it reads"
        )
    reader = open_reader(src)
    try:
        ros1 = not reader.is2
        if ros1 != dest.name.lower().endswith(".bag"):
            raise EdgeqError(
                f"decisions bag {shown(dest)}: the input is a ROS {'1' if ros1 else '2'} bag; give "
                + ("a .bag file" if ros1 else "a new folder name (a ROS 2 bag)")
            )
        ts = _typestore(ros1)
        mcap_storage = src.suffix.lower() == ".mcap" or any(p.suffix == ".mcap" for p in src.glob("*.mcap"))
        with _new_bag_path(dest, folder=not ros1) as out:
            _copy(reader, ts, _open_writer(out, ros1, mcap_storage), records, base_frame)
    except EdgeqError:
        raise
    except Exception as e:
        raise bag_error(src, e) from None
    finally:
        reader.close()
    return dest


def _open_writer(out: Path, ros1: bool, mcap_storage: bool) -> Any:
    """A ``rosbags`` writer of a new bag at ``out``: ROS 1, or ROS 2 with MCAP or SQLite storage."""
    if ros1:
        from rosbags.rosbag1 import Writer

        return Writer(out)
    from rosbags.rosbag2 import StoragePlugin, Writer

    storage = StoragePlugin.MCAP if mcap_storage else StoragePlugin.SQLITE3
    return Writer(out, version=9, storage_plugin=storage)


def _copy(reader: Any, ts: Any, writer: Any, records: List[Any], base_frame: str) -> None:
    """Every message of ``reader`` into ``writer``, with the decision topics of ``records`` in stamp order."""
    ros1 = not reader.is2
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer:
        conns = {}
        for c in reader.connections:
            if ros1:
                conns[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            else:
                conns[c.id] = writer.add_connection(
                    c.topic, c.msgtype, typestore=reader.typestore if hasattr(reader, "typestore") else ts
                )
        mine = {t: writer.add_connection(t, n, typestore=ts) for t, n in TOPICS.items()}
        pending = sorted(records, key=lambda r: int(r["stamp_ns"]))
        i = 0
        for c, t, raw in reader.messages():
            while i < len(pending) and int(pending[i]["stamp_ns"]) <= t:
                _write_record(writer, mine, ts, serialize, pending[i], base_frame)
                i += 1
            writer.write(conns[c.id], t, raw)
        for rec in pending[i:]:
            _write_record(writer, mine, ts, serialize, rec, base_frame)


def _write_record(
    writer: Any, mine: Dict[str, Any], ts: Any, serialize: Any, rec: Any, base_frame: str
) -> None:
    for topic, msg in decision_messages(ts, rec, base_frame):
        writer.write(mine[topic], int(rec["stamp_ns"]), bytes(serialize(msg, TOPICS[topic])))
