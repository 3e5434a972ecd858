"""The ROS 1 node's latency on a real roscore: simulator camera frames in, the node's actions out.

    python examples/ros1_latency.py MODEL [--frames 100] [--hz 5] [--backend ort-fp32] [--json out.json]

Starts ``roscore`` on a free local port (its ROS_HOME in a temporary folder), the camera pose on
``/tf_static`` (a tf2 static broadcaster: base_link -> camera_link -> the optical frame), and the
node (``edgeq ros1 MODEL`` as its own process, default topics). Then publishes the simulator's
camera frames (``tests/robot/scene.py``: CameraInfo, rgb8 colour, 32FC1 depth, stamped with the
time of publishing) at ``--hz``, collects the node's ``~decision`` messages, stops the node with
SIGINT and prints:

- the node's latency from the depth message's stamp to the published action (p50, p90, max over
  the timed frames, from each decision's ``latency_ms``);
- the decision step the node's loop measured (``work_ms``: heightmap, network, target) and the
  runtime's network step (``stages.total``), from the node's figures at shutdown;
- per frame, latency minus that frame's decision step (``step_ms`` of its decision): what the
  node adds (transport, decoding, pairing, tf, hand-over, publishing; target: <= 5 ms);
- after the node has stopped: how many of its decisions equal ``Runtime.step_camera`` on the
  same frames (same model and backend), and which frames differ.

Needs ROS 1 importable (``make setup-ros``); run it from a checkout of edgeq (the scene is the tests').
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BOUND = 120.0  # seconds: a generous bound on any one wait (the node's start included)


def scene() -> Any:
    spec = importlib.util.spec_from_file_location("edgeq_scene", ROOT / "tests" / "robot" / "scene.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def wait(predicate: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + BOUND
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f"error: no {what} within {BOUND:g} s")
        time.sleep(0.05)


def pct(values: Any) -> Dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {
        "p50": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--hz", type=float, default=5.0, help="publishing rate (default 5 Hz)")
    p.add_argument("--backend", default="ort-fp32")
    p.add_argument("--json", type=Path, help="write the figures here")
    a = p.parse_args()
    if not 1 <= a.frames <= 10_000 or not 0 < a.hz <= 100:
        raise SystemExit("error: expected --frames 1 .. 10000 and --hz in (0, 100]")

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    home = tempfile.mkdtemp(prefix="edgeq-ros-home-")
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOSTNAME="127.0.0.1", ROS_HOME=home)
    env.pop("ROS_IP", None)
    os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_HOSTNAME", "ROS_HOME")})
    try:
        import rosgraph
        import rospy
        import tf2_ros
        from geometry_msgs.msg import TransformStamped
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String
    except ImportError as e:
        raise SystemExit(f"error: ROS 1 is not importable ({e}); run `make setup-ros`") from None

    sc = scene()
    frames = sc.camera_frames(a.frames, seed=0)
    core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL)
    node = None
    try:
        wait(lambda: rosgraph.Master("/edgeq_latency").is_online(), "roscore")
        rospy.init_node("edgeq_latency", disable_signals=True)
        decisions: Dict[int, Dict[str, Any]] = {}
        got = threading.Condition()

        def on_decision(msg: Any) -> None:
            d = json.loads(msg.data)
            with got:
                decisions[int(d["stamp_ns"])] = d
                got.notify_all()

        sub = rospy.Subscriber("/edgeq/decision", String, on_decision)
        pubs = {
            "info": rospy.Publisher("/camera/aligned_depth_to_color/camera_info", CameraInfo, queue_size=10),
            "color": rospy.Publisher("/camera/color/image_raw", Image, queue_size=10),
            "depth": rospy.Publisher("/camera/aligned_depth_to_color/image_raw", Image, queue_size=10),
        }
        optical = "camera_color_optical_frame"
        statics = []
        links = (("base_link", "camera_link", sc.LINK), ("camera_link", optical, sc.OPTICAL))
        for parent, child, mat in links:
            t = TransformStamped()
            t.header.stamp, t.header.frame_id, t.child_frame_id = rospy.Time.now(), parent, child
            tr, r = t.transform.translation, t.transform.rotation
            tr.x, tr.y, tr.z = (float(v) for v in mat[:3, 3])
            r.x, r.y, r.z, r.w = sc.quaternion(mat)
            statics.append(t)
        broadcaster = tf2_ros.StaticTransformBroadcaster()
        broadcaster.sendTransform(statics)
        cmd = [sys.executable, "-m", "edgeq", "ros1", a.model, "--backend", a.backend]
        node = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait(lambda: all(q.get_num_connections() > 0 for q in pubs.values()), "node subscriptions")
        wait(lambda: sub.get_num_connections() > 0, "node publisher")

        def image(ns: int, array: np.ndarray, encoding: str) -> Any:
            raw = np.ascontiguousarray(array).tobytes()
            h, w = array.shape[:2]
            msg = Image(height=h, width=w, encoding=encoding, is_bigendian=0, step=len(raw) // h, data=raw)
            msg.header.stamp, msg.header.frame_id = rospy.Time(ns // 10**9, ns % 10**9), optical
            return msg

        def publish(color: np.ndarray, depth: np.ndarray) -> int:
            ns = rospy.Time.now().to_nsec()
            info = CameraInfo(height=depth.shape[0], width=depth.shape[1], distortion_model="plumb_bob")
            info.header.stamp, info.header.frame_id = rospy.Time(ns // 10**9, ns % 10**9), optical
            info.K, info.D = [float(v) for v in sc.K.ravel()], [0.0] * 5
            pubs["info"].publish(info)
            pubs["color"].publish(image(ns, color, "rgb8"))
            pubs["depth"].publish(image(ns, depth.astype("<f4"), "32FC1"))
            return ns

        # until the node's tf listener holds /tf_static, frames are skipped: warm up on frame 0
        deadline = time.monotonic() + BOUND
        while not decisions:
            if time.monotonic() > deadline:
                raise SystemExit(f"error: no first decision within {BOUND:g} s")
            publish(*frames[0])
            with got:
                got.wait_for(lambda: bool(decisions), timeout=2.0)
        time.sleep(1.0)  # the warm-up frames' decisions are all in before the timed frames
        warm = len(decisions)
        stamps = []
        start = time.monotonic()
        for i, (color, depth) in enumerate(frames):
            due = start + i / a.hz
            time.sleep(max(0.0, due - time.monotonic()))
            stamps.append(publish(color, depth))
        with got:
            got.wait_for(lambda: stamps[-1] in decisions, timeout=BOUND)
        timed = [decisions[s] for s in stamps if s in decisions]
        keys = [tuple(decisions[s]["key"]) if s in decisions else None for s in stamps]
    finally:
        if node is not None:
            node.send_signal(signal.SIGINT)
            try:
                _, err = node.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                node.kill()
                _, err = node.communicate()
        core.send_signal(signal.SIGINT)
        try:
            core.wait(timeout=30)
        except subprocess.TimeoutExpired:
            core.kill()
    if node.returncode != 0:
        raise SystemExit(f"error: the node exited {node.returncode}: {err[-2000:]}")
    figures = json.loads(err.strip().splitlines()[-1])
    from edgeq import Runtime

    rt = Runtime(a.model, backend=a.backend)
    try:
        ref = [rt.step_camera(c, d, sc.K, sc.POSE, previous=None).key() for c, d in frames]
    finally:
        rt.close()
    lat = pct([d["latency_ms"] for d in timed])
    loop = figures["loop"]
    work, network = loop["work_ms"], loop["stages"]["total"]
    out = {
        "model": a.model,
        "backend": a.backend,
        "hz": a.hz,
        "frames_published": len(stamps),
        "decisions_on_timed_frames": len(timed),
        "warm_up_decisions": warm,
        "latency_ms": lat,
        "decision_step_ms": {"p50": work["p50"], "max": work["max"]},
        "network_step_ms": {"p50": network["p50_ms"], "mean": network["mean_ms"]},
        "step_ms": pct([d["step_ms"] for d in timed]),
        "node_adds_ms": pct([d["latency_ms"] - d["step_ms"] for d in timed]),
        # of which: stamp -> pair handed over (transport, decoding, pairing, tf), the wait for the
        # worker (a frame that comes while it still decides the previous one), publishing
        "received_ms": pct([d["received_ms"] for d in timed]),
        "wait_ms": pct([d["wait_ms"] for d in timed]),
        "publish_ms": pct([d["latency_ms"] - d["received_ms"] - d["wait_ms"] - d["step_ms"] for d in timed]),
        "equal_to_step_camera": sum(k == r for k, r in zip(keys, ref)),
        "different": [i for i, (k, r) in enumerate(zip(keys, ref)) if k is not None and k != r],
        "node_figures": figures,
        "loadavg": list(os.getloadavg()),
    }
    print(json.dumps({k: v for k, v in out.items() if k != "node_figures"}, indent=1))
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
