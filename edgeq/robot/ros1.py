"""A ROS 1 node: camera topics in, the policy's action out (``edgeq ros1 MODEL`` or
``python -m edgeq.robot.ros1 MODEL``).

Subscribes to a colour image (``sensor_msgs/Image``, or ``CompressedImage`` when the topic ends
in ``/compressed``), a depth image registered to it (16UC1 mm or 32FC1 m) and its
``CameraInfo``; pairs colour and depth by stamp (:class:`~edgeq.robot.pairing.Pairer`, the slop
of ``ApproximateTimeSynchronizer``) and hands each pair to a :class:`edgeq.ClosedLoop`, which
decides on the newest pair only (a pair that arrives while it works replaces the waiting one,
and is counted as dropped). Per decision it publishes, stamped with the depth image's stamp:

- ``~action`` (``geometry_msgs/PoseStamped``, in the base frame): where the gripper goes, yawed by
  the action's angle;
- ``~decision`` (``std_msgs/String``, JSON readable without edgeq): primitive, rotation, pixel,
  angle, Q, position, key, the mode that decided, the input stamp, the node's latency (depth
  stamp -> published), its wait for the worker and the decision step's own time;
- ``~q_map`` (``sensor_msgs/Image`` 32FC1, when ``~publish_q`` is true): the best Q over
  rotations of the winning primitive's coarse map.

The camera pose comes from tf2 (``~camera_frame`` [the depth image's frame_id] in ``~base_frame``
[``base_link``], looked up at the depth stamp) or from ``~pose_file`` (VPG's ``camera_pose.txt``).
ROS params (private): ``color_topic``, ``depth_topic``, ``info_topic``, ``base_frame``,
``camera_frame``, ``pose_file``, ``slop``, ``track``, ``rectified``, ``publish_q``, ``tf_timeout``.
Ctrl-C (SIGINT) stops it cleanly: the loop is joined, the runtime closed, the figures printed.

``rospy`` and the message packages come from the system's ROS 1 (``make setup-ros``); the
conversion of every message is :mod:`edgeq.robot.messages`.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any, Dict, List, Optional

import numpy as np

from ..errors import EdgeqError
from . import messages as m
from .pairing import Pairer

DEFAULTS: Dict[str, Any] = {
    "color_topic": "/camera/color/image_raw",
    "depth_topic": "/camera/aligned_depth_to_color/image_raw",
    "info_topic": "/camera/aligned_depth_to_color/camera_info",
    "base_frame": "base_link",
    "camera_frame": "",
    "pose_file": "",
    "slop": 0.02,
    "track": "best",
    "rectified": False,
    "publish_q": False,
    "tf_timeout": 0.5,
}


def import_rospy() -> Any:
    """``rospy``, or one line saying how to install ROS 1 for edgeq."""
    try:
        import rospy  # noqa: F401
        from geometry_msgs.msg import PoseStamped  # noqa: F401
        from sensor_msgs.msg import CameraInfo, Image  # noqa: F401
        from std_msgs.msg import String  # noqa: F401
    except ImportError as e:
        raise EdgeqError(
            f"ROS 1 is not importable here ({e}); install it with: make setup-ros (Debian's ros-core, "
            "python3-rospy, python3-sensor-msgs, python3-geometry-msgs, python3-tf2-ros, seen by the .venv)"
        ) from None
    return rospy


class Ros1Node:
    """The node's state: subscriptions, pairing, the loop, publishers (module docstring)."""

    def __init__(self, runtime: Any, params: Optional[Dict[str, Any]] = None) -> None:
        from ..runtime.closed_loop import ClosedLoop
        from .replay import best_maps, decision_mode

        rospy = import_rospy()
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from std_msgs.msg import String

        self.rospy, self.runtime = rospy, runtime
        p = dict(DEFAULTS)
        p.update({k: rospy.get_param("~" + k, v) for k, v in DEFAULTS.items()})
        p.update(params or {})
        self.params = p
        self.pose = None
        if p["pose_file"]:
            from .poses import read_pose

            self.pose = read_pose(p["pose_file"])
        else:
            import tf2_ros

            self.tf_buffer = tf2_ros.Buffer()
            self.tf_listener = tf2_ros.TransformListener(self.tf_buffer)
        self.pairer = Pairer(float(p["slop"]))
        self.k: Optional[np.ndarray] = None
        self.counts = {"no_camera_info": 0, "no_transform": 0, "bad_frame": 0}
        self._lock = threading.Lock()
        self._best_maps, self._mode = best_maps, decision_mode
        self.loop = ClosedLoop(runtime, track=str(p["track"]), callback=self._publish)
        self.pub_action = rospy.Publisher("~action", PoseStamped, queue_size=10)
        self.pub_decision = rospy.Publisher("~decision", String, queue_size=10)
        self.pub_q = rospy.Publisher("~q_map", Image, queue_size=2) if p["publish_q"] else None
        self._msgs = (PoseStamped, String, Image)
        self.latencies: List[float] = []
        self.warm_up()
        self.loop.start()  # before the subscriptions: the first pair finds the loop running
        color_type = CompressedImage if str(p["color_topic"]).endswith("/compressed") else Image
        self.subs = [
            rospy.Subscriber(p["info_topic"], CameraInfo, self._on_info, queue_size=2),
            rospy.Subscriber(p["color_topic"], color_type, self._on_image, "color", queue_size=2),
            rospy.Subscriber(p["depth_topic"], Image, self._on_image, "depth", queue_size=2),
        ]

    # -- input ----------------------------------------------------------------------------------
    def _on_info(self, msg: Any) -> None:
        try:
            k = m.camera_matrix(msg, bool(self.params["rectified"]))
        except EdgeqError as e:
            self.rospy.logerr_throttle(5.0, f"edgeq: {e}")
            return
        with self._lock:
            self.k = k

    def _on_image(self, msg: Any, stream: str) -> None:
        with self._lock:
            pairs = self.pairer.push(stream, m.stamp_ns(msg.header.stamp), msg)
            k = self.k
        for (_, cmsg), (stamp, dmsg) in pairs:
            self._submit(cmsg, dmsg, stamp, k)

    def _submit(self, cmsg: Any, dmsg: Any, stamp: int, k: Optional[np.ndarray]) -> None:
        from ..runtime.closed_loop import Frame

        if k is None:
            self.counts["no_camera_info"] += 1
            return
        try:
            color, depth = m.color_image(cmsg), m.depth_image(dmsg)
            if color.shape[:2] != depth.shape:
                raise EdgeqError(f"colour {color.shape[:2]} and depth {depth.shape} differ in size")
            pose = self.pose if self.pose is not None else self._lookup(dmsg, stamp)
            if pose is None:
                return
            meta = {"stamp_ns": stamp, "received": time.time()}
            self.loop.submit(Frame(color, depth, self.loop.clock(), k, pose, meta))
        except EdgeqError as e:
            self.counts["bad_frame"] += 1
            self.rospy.logerr_throttle(5.0, f"edgeq: frame at {stamp / 1e9:.3f} s skipped: {e}")

    def _lookup(self, dmsg: Any, stamp: int) -> Optional[np.ndarray]:
        rospy = self.rospy
        source = self.params["camera_frame"] or m.frame_id(dmsg)
        try:
            t = self.tf_buffer.lookup_transform(
                self.params["base_frame"],
                source,
                rospy.Time(stamp // 1_000_000_000, stamp % 1_000_000_000),
                rospy.Duration(float(self.params["tf_timeout"])),
            )
        except Exception as e:  # tf2's LookupException, ExtrapolationException, ...
            self.counts["no_transform"] += 1
            rospy.logwarn_throttle(5.0, f"edgeq: no transform {source} -> {self.params['base_frame']}: {e}")
            return None
        return m.transform_matrix(t, f"tf {source} -> {self.params['base_frame']}")

    # -- output ---------------------------------------------------------------------------------
    def _publish(self, d: Any) -> None:  # the loop's worker thread, right after the decision
        rospy = self.rospy
        PoseStamped, String, Image = self._msgs
        a, stamp = d.action, int(d.meta["stamp_ns"])
        header_stamp = rospy.Time(stamp // 1_000_000_000, stamp % 1_000_000_000)
        msg = PoseStamped()
        msg.header.stamp, msg.header.frame_id = header_stamp, self.params["base_frame"]
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in a.position)
        q = m.yaw_quaternion(a.angle_deg)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = q
        latency = time.time() - stamp / 1e9
        self.latencies.append(latency)
        info = {
            **a.to_dict(),
            "key": list(a.key()),
            "mode": self._mode(self.runtime, a),
            "stamp_ns": stamp,
            "latency_ms": latency * 1000.0,  # depth stamp -> published
            "received_ms": (d.meta["received"] - stamp / 1e9) * 1000.0,  # depth stamp -> pair handed over
            "wait_ms": (d.taken - d.stamp) * 1000.0,  # handed over -> the worker took it
            "step_ms": (d.ready - d.taken) * 1000.0,  # the decision step: heightmap, network, target
        }
        self.pub_action.publish(msg)
        self.pub_decision.publish(String(data=json.dumps(info)))
        if self.pub_q is not None:
            maps = self._best_maps(self.runtime.last_coarse)
            fields = m.image_fields(maps[a.primitive_index])
            img = Image(**dict(fields, data=fields["data"].tobytes()))
            img.header.stamp, img.header.frame_id = header_stamp, self.params["base_frame"]
            self.pub_q.publish(img)

    # -- lifetime -------------------------------------------------------------------------------
    def warm_up(self, steps: int = 3) -> None:
        """A backend's first calls are slow: a few steps on an empty table before the first frame."""
        h, w = (int(v) for v in self.runtime.spec.heightmap_size)
        for _ in range(steps):
            self.runtime.step(np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32), previous=None)
        self.runtime.reset_stats()

    def spin(self) -> Dict[str, Any]:
        """Run until ROS shuts down or SIGINT (the node's normal stop: handled here, so the process
        exits 0 after the figures); returns the figures."""
        import signal

        rospy = self.rospy
        stop = threading.Event()
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, lambda *_: stop.set()) if main else None
        try:
            while not rospy.is_shutdown() and not stop.is_set():
                self.loop.wait(timeout=0.25)
        except KeyboardInterrupt:
            pass
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
            rospy.signal_shutdown("edgeq node stopping")
            for s in self.subs:
                s.unregister()
            self.loop.stop(raise_error=False)
        return self.figures()

    def figures(self) -> Dict[str, Any]:
        lat = np.asarray(self.latencies) * 1000.0
        out: Dict[str, Any] = {"loop": self.loop.stats_dict(), "skipped": dict(self.counts)}
        out["skipped"].update({k: v for k, v in self.pairer.counts.items() if k != "pairs"})
        if lat.size:
            out["latency_ms"] = {"p50": float(np.median(lat)), "max": float(lat.max()), "n": int(lat.size)}
        return out


def run(
    model: Any,
    backend: str = "auto",
    refine: str = "auto",
    threads: Optional[int] = None,
    argv: Optional[List[str]] = None,
) -> Dict[str, Any]:
    """Start a node named ``edgeq`` (remappings and ``_param:=value`` in ``argv``) and spin it."""
    rospy = import_rospy()
    from ..runtime import Runtime

    rt = Runtime(model, backend=backend, threads=threads, refine=refine)
    try:
        rospy.init_node("edgeq", argv=argv, disable_signals=True)
        node = Ros1Node(rt)
        rospy.loginfo(f"edgeq: {rt.describe()}; params {node.params}")
        figures = node.spin()
    finally:
        rt.close()
    return figures


def main(argv: Optional[List[str]] = None) -> None:
    import argparse

    args = list(sys.argv if argv is None else argv)
    rospy_args = [a for a in args[1:] if ":=" in a]
    parser = argparse.ArgumentParser(prog="python -m edgeq.robot.ros1", description=__doc__.split("\n")[0])
    parser.add_argument("model")
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--refine", default="auto")
    parser.add_argument("--threads", type=int, default=None)
    opts = parser.parse_args([a for a in args[1:] if ":=" not in a])
    try:
        figures = run(opts.model, opts.backend, opts.refine, opts.threads, [args[0]] + rospy_args)
    except EdgeqError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(figures, default=float), file=sys.stderr)


if __name__ == "__main__":
    main()
