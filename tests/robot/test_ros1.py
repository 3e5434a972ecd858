"""The ROS 1 node against a real roscore: simulator camera frames in, the node's actions out.

The test starts ``roscore`` on a free port (ROS_MASTER_URI, ROS_HOSTNAME=127.0.0.1, ROS_HOME in
tmp), runs the node as its own process (``edgeq ros1``) with the camera pose on
``/tf_static`` (a real tf2 static broadcaster), publishes each frame's CameraInfo, colour and
depth, and waits for that frame's decision before the next (so the latest-frame rule drops
nothing). The node's decisions (its ``~decision`` JSON and ``~action`` PoseStamped) must be those
of ``Runtime.step_camera`` on the same frames: 32FC1 and rgb8 are lossless, so the node decides
on the same arrays (error 0). Every wait is on an event with a generous bound, never a sleep.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from decisions import assert_same_decision

from .conftest import FIXTURES
from .scene import LINK, OPTICAL, POSE, K, quaternion

try:
    import rospy
    import tf2_ros
    from geometry_msgs.msg import PoseStamped, TransformStamped
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String
except ImportError as e:  # pragma: no cover - depends on the machine
    pytest.skip(f"ROS 1 (rospy) is not importable ({e}): run `make setup-ros`", allow_module_level=True)

BOUND = 120.0  # seconds: a generous bound on any one message (a node's first step included)
N = 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, what: str, bound: float = BOUND) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + bound
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {bound:g} s")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def master(tmp_path_factory):  # type: ignore[no-untyped-def]
    home = tmp_path_factory.mktemp("ros_home")
    port = _free_port()
    env = dict(
        os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOSTNAME="127.0.0.1", ROS_HOME=str(home)
    )
    env.pop("ROS_IP", None)
    os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME")})
    core = subprocess.Popen(
        ["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    import rosgraph

    _wait(lambda: rosgraph.Master("/edgeq_test").is_online(), "roscore")
    rospy.init_node("edgeq_test", disable_signals=True)
    yield env
    rospy.signal_shutdown("test done")
    core.send_signal(signal.SIGINT)
    try:
        core.wait(timeout=30)
    except subprocess.TimeoutExpired:
        core.kill()


def _header(msg, ns: int, frame: str):  # type: ignore[no-untyped-def]
    msg.header.stamp = rospy.Time(ns // 10**9, ns % 10**9)
    msg.header.frame_id = frame
    return msg


def _image(ns: int, array: np.ndarray, encoding: str):  # type: ignore[no-untyped-def]
    a = np.ascontiguousarray(array)
    h, w = a.shape[:2]
    raw = a.tobytes()
    return _header(
        Image(height=h, width=w, encoding=encoding, is_bigendian=0, step=len(raw) // h, data=raw),
        ns,
        "camera_color_optical_frame",
    )


def _static_tf() -> tf2_ros.StaticTransformBroadcaster:
    out = []
    for parent, child, mat in (
        ("base_link", "camera_link", LINK),
        ("camera_link", "camera_color_optical_frame", OPTICAL),
    ):
        t = TransformStamped()
        t.header.stamp, t.header.frame_id, t.child_frame_id = rospy.Time.now(), parent, child
        t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (
            float(v) for v in mat[:3, 3]
        )
        r = t.transform.rotation
        r.x, r.y, r.z, r.w = quaternion(mat)
        out.append(t)
    b = tf2_ros.StaticTransformBroadcaster()
    b.sendTransform(out)
    return b


def test_node_publishes_step_camera_s_actions(master, rt, frames) -> None:  # type: ignore[no-untyped-def]
    ns = "/edgeq"
    decisions, actions = {}, {}
    got = threading.Condition()

    def on_decision(msg) -> None:  # type: ignore[no-untyped-def]
        d = json.loads(msg.data)
        with got:
            decisions[d["stamp_ns"]] = (d, time.time())
            got.notify_all()

    def on_action(msg) -> None:  # type: ignore[no-untyped-def]
        with got:
            actions[msg.header.stamp.to_nsec()] = msg
            got.notify_all()

    subs = [
        rospy.Subscriber(f"{ns}/decision", String, on_decision),
        rospy.Subscriber(f"{ns}/action", PoseStamped, on_action),
    ]
    pubs = {
        "info": rospy.Publisher("/camera/aligned_depth_to_color/camera_info", CameraInfo, queue_size=10),
        "color": rospy.Publisher("/camera/color/image_raw", Image, queue_size=10),
        "depth": rospy.Publisher("/camera/aligned_depth_to_color/image_raw", Image, queue_size=10),
    }
    broadcaster = _static_tf()
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "edgeq",
            "ros1",
            str(FIXTURES / "tiny-160.onnx"),
            "--backend",
            "ort-fp32",
            "_slop:=0.01",
        ],
        env=master,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait(lambda: all(p.get_num_connections() > 0 for p in pubs.values()), "node subscriptions")
        _wait(lambda: all(s.get_num_connections() > 0 for s in subs), "node publishers")
        refs = []

        def publish(color, depth) -> int:  # type: ignore[no-untyped-def]
            stamp = rospy.Time.now().to_nsec()
            info = CameraInfo(height=depth.shape[0], width=depth.shape[1], distortion_model="plumb_bob")
            info = _header(info, stamp, "camera_color_optical_frame")
            info.K, info.D = [float(v) for v in K.ravel()], [0.0] * 5
            pubs["info"].publish(info)
            pubs["color"].publish(_image(stamp, color, "rgb8"))
            pubs["depth"].publish(_image(stamp, depth.astype("<f4"), "32FC1"))
            return stamp

        # the node's tf listener may not hold /tf_static yet: frame 0 until a first decision comes
        first = []
        deadline = time.monotonic() + BOUND
        while not decisions:
            assert time.monotonic() < deadline, f"no first decision within {BOUND:g} s"
            first.append(publish(*frames[0]))
            with got:
                got.wait_for(lambda: bool(decisions), timeout=2.0)
        for i, (color, depth) in enumerate(frames[:N]):
            a = rt.step_camera(color, depth, K, POSE, previous=None)
            refs.append((a, rt.last_q.copy()))
            stamps = first if i == 0 else [publish(color, depth)]
            with got:
                assert got.wait_for(
                    lambda ss=stamps: any(s in decisions and s in actions for s in ss), BOUND
                ), f"no decision for frame {i} within {BOUND:g} s"
            for stamp in stamps:
                if stamp not in decisions:
                    continue
                d, _ = decisions[stamp]
                assert_same_decision(d["key"], refs[-1][1], error=0.0)
                assert 0 < d["step_ms"] < d["latency_ms"]  # the step is a part of stamp -> published
                assert d["wait_ms"] >= 0
                p = actions[stamp].pose
                assert actions[stamp].header.frame_id == "base_link"
                assert (p.position.x, p.position.y, p.position.z) == pytest.approx(a.position)
                yaw = 2 * np.degrees(np.arctan2(p.orientation.z, p.orientation.w))
                assert yaw % 360 == pytest.approx(a.angle_deg % 360)
                print(
                    f"frame {i}: node latency {d['latency_ms']:.1f} ms (depth stamp -> published), "
                    f"pair handed to the loop {d['received_ms']:.1f} ms after the stamp"
                )
    finally:
        node.send_signal(signal.SIGINT)
        try:
            out, err = node.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            node.kill()
            out, err = node.communicate()
        for s in subs:
            s.unregister()
        del broadcaster
    assert node.returncode == 0, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    figures = json.loads(err.strip().splitlines()[-1])
    assert figures["loop"]["decisions"] == len(decisions) >= N  # every decision was published
