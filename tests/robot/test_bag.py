"""Bags written with rosbags from the simulator's camera frames, replayed: decisions = step_camera.

The reference is ``Runtime.step_camera`` on the frames the bag was written from (not on what the
reader decoded). 32FC1 and rgb8 are lossless, so the decoded arrays are the written ones bit
for bit (asserted), and the loop's heightmap and Q maps are the same arithmetic on the same
session: the decisions must be equal wherever the reference decision has any margin (error 0).
16UC1 is rounded to millimetres; its reference is step_camera on those millimetres, 0 = NaN.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from decisions import assert_same_decision

from edgeq.errors import EdgeqError
from edgeq.robot.bag import BagFrames
from edgeq.robot.record import McapRecorder, write_decisions_bag
from edgeq.robot.replay import run

from .conftest import FIXTURES
from .scene import PERIOD_NS, POSE, START_NS, K, write_bag


def _reference(rt, frames):  # type: ignore[no-untyped-def]
    out = []
    for color, depth in frames:
        a = rt.step_camera(color, depth, K, POSE, previous=None)
        out.append((a.key(), rt.last_q.copy()))
    return out


def _sha(path: Path) -> str:
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    return hashlib.sha256(b"".join(f.read_bytes() for f in files if f.is_file())).hexdigest()


@pytest.mark.parametrize("suffix", [".bag", ".db3", ".mcap"])
def test_three_formats_decide_as_step_camera(tmp_path: Path, rt, frames, suffix: str) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / f"cam{suffix}", frames)
    before = _sha(bag)
    with BagFrames(bag) as src:
        got = list(src)
        assert src.topics()["depth"] == "/camera/aligned_depth_to_color/image_raw"
    assert [f.stamp_ns for f in got] == [START_NS + i * PERIOD_NS for i in range(len(frames))]
    for f, (color, depth) in zip(got, frames):
        np.testing.assert_array_equal(f.color, color)
        np.testing.assert_array_equal(f.depth, depth)
        np.testing.assert_array_equal(f.intrinsics, K)
        np.testing.assert_allclose(f.pose, POSE, atol=1e-12)  # /tf_static chain: two quaternions
    ref = _reference(rt, frames)
    with BagFrames(bag) as src:
        report = run(rt, src)
    assert report["decided"] == len(frames) and report["dropped_by_loop"] == 0
    for rec, (_key, q) in zip(report["decisions"], ref):
        assert_same_decision(rec["key"], q, error=0.0)
    assert _sha(bag) == before  # the input is never written


def test_16uc1_bgr8_padded_big_endian(tmp_path: Path, rt, frames) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / "mm.bag", frames[:3], "16UC1", "bgr8", {"pad": 6, "bigendian": True})
    with BagFrames(bag) as src:
        report = run(rt, src)
    for rec, (color, depth) in zip(report["decisions"], frames):
        mm = np.rint(depth * 1000.0).astype(np.uint16).astype(np.float32)
        metres = np.where(mm == 0, np.nan, mm * np.float32(0.001)).astype(np.float32)
        a = rt.step_camera(color, metres, K, POSE, previous=None)
        assert_same_decision(rec["key"], rt.last_q, error=0.0)
        assert tuple(rec["key"]) == a.key()


def test_recording_reads_back_with_the_mcap_reader(tmp_path: Path, rt, frames) -> None:  # type: ignore[no-untyped-def]
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")
    from mcap.reader import make_reader

    from edgeq.runtime.camera import from_rgbd

    bag = write_bag(tmp_path / "cam.mcap", frames[:3])
    out = tmp_path / "rec.mcap"
    with BagFrames(bag) as src, McapRecorder(out) as rec:
        report = run(rt, src, sink=rec)
    seen = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[mcap_ros2.DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, []).append((schema.name, message.log_time, msg))
    assert {t: v[0][0] for t, v in seen.items()} == {
        "/edgeq/heightmap/color": "sensor_msgs/msg/Image",
        "/edgeq/heightmap/depth": "sensor_msgs/msg/Image",
        "/edgeq/q/push": "sensor_msgs/msg/Image",
        "/edgeq/q/grasp": "sensor_msgs/msg/Image",
        "/edgeq/action": "geometry_msgs/msg/PoseStamped",
        "/edgeq/marker": "visualization_msgs/msg/Marker",
        "/edgeq/q": "std_msgs/msg/Float32",
        "/edgeq/decision": "std_msgs/msg/String",
    }  # the ROS 2 schema names Foxglove draws as images, poses and markers
    spec = rt.spec
    for i, (d, (color, depth)) in enumerate(zip(report["decisions"], frames)):
        _, t, pose = seen["/edgeq/action"][i]
        assert t == START_NS + i * PERIOD_NS  # stamped like the input
        assert pose.header.frame_id == "base_link"
        assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == pytest.approx(
            d["position"]
        )
        yaw = 2 * np.arctan2(pose.pose.orientation.z, pose.pose.orientation.w)
        assert np.rad2deg(yaw) % 360 == pytest.approx(d["angle_deg"] % 360)
        img = seen["/edgeq/heightmap/depth"][i][2]
        got = np.frombuffer(bytes(img.data), dtype="<f4").reshape(img.height, img.width)
        np.testing.assert_array_equal(
            got, from_rgbd(color, depth, K, POSE, spec.workspace, spec.resolution)[1]
        )
        text = json.loads(seen["/edgeq/decision"][i][2].data)
        assert text["primitive"] == d["primitive"] and text["q"] == pytest.approx(d["q"])
        assert seen["/edgeq/q"][i][2].data == pytest.approx(d["q"], rel=1e-6)  # float32


@pytest.mark.parametrize("suffix", [".bag", ".mcap"])
def test_decisions_bag_beside_the_input(tmp_path: Path, rt, frames, suffix: str) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / f"cam{suffix}", frames[:2])
    src_path = bag if suffix == ".bag" else bag.parent
    before = _sha(src_path)
    with BagFrames(src_path) as src:
        report = run(rt, src)
    dest = tmp_path / ("out.bag" if suffix == ".bag" else "out")
    write_decisions_bag(src_path, dest, report["decisions"])
    with pytest.raises(EdgeqError, match="input bag"):
        write_decisions_bag(src_path, src_path, report["decisions"])
    assert _sha(src_path) == before
    with BagFrames(dest) as copy:
        assert len(list(copy)) == 2  # the input's frames are all there
        topics = {c.topic: c.msgcount for c in copy.reader.connections}
    assert topics["/edgeq/action"] == 2 and topics["/camera/color/image_raw"] == 2


def test_cli_bag_json(tmp_path: Path, run_cli, rt, frames) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / "cam.db3", frames[:3])
    out = tmp_path / "r.json"
    code, _, err = run_cli(
        [
            "loop",
            FIXTURES / "tiny-160.onnx",
            "--backend",
            "ort-fp32",
            "--bag",
            bag,
            "--json",
            out,
            "--record",
            tmp_path / "r.mcap",
            "--no-progress",
        ]
    )
    assert code == 0, err
    report = json.loads(out.read_text())
    for rec, (_key, q) in zip(report["decisions"], _reference(rt, frames[:3])):
        assert_same_decision(rec["key"], q, error=0.0)
    assert report["decided"] == 3 and report["skipped"]["unpaired_depth"] == 0
    assert {"wall_per_decision_ms", "decision_step_ms", "overhead_fraction", "latency_ms"} <= set(report)
    assert (tmp_path / "r.mcap").stat().st_size > 0


# -- bad input ------------------------------------------------------------------------------------
def _one_line(call, text: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EdgeqError) as e:
        call()
    assert text in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_truncated_bag(tmp_path: Path, frames) -> None:  # type: ignore[no-untyped-def]
    for suffix in (".bag", ".mcap", ".db3"):
        bag = write_bag(tmp_path / f"t{suffix[1:]}{suffix}", frames[:2])
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
        _one_line(lambda c=cut: list(BagFrames(c)), "cannot be read")


def test_topics_missing_or_ambiguous(tmp_path: Path, frames) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / "nodepth.bag", frames[:1], options={"no_depth": True})
    _one_line(lambda: BagFrames(bag), "no depth topic; topics: /camera/color/image_raw (sensor_msgs/Image)")
    two = write_bag(tmp_path / "two.bag", frames[:1], options={"extra_color": True})
    _one_line(lambda: BagFrames(two), "2 colour topics, give one with --color-topic")
    with BagFrames(two, color_topic="/camera/color/image_raw") as src:
        assert len(list(src)) == 1
    _one_line(lambda: BagFrames(two, color_topic="/nope"), "colour topic '/nope' is not in the bag")


def test_bad_frames_are_one_line(tmp_path: Path, frames) -> None:  # type: ignore[no-untyped-def]
    small = [(c[:120, :160], d) for c, d in frames[:1]]
    bad = {
        "sizes": (write_bag(tmp_path / "s.bag", small), "differ in size"),
        "encoding": (
            write_bag(tmp_path / "e.bag", frames[:1], "32FC1", "yuv422"),
            "colour encoding 'yuv422'",
        ),
        "k": (write_bag(tmp_path / "k.bag", frames[:1], options={"k": np.zeros((3, 3))}), "uncalibrated"),
        "d": (write_bag(tmp_path / "d.bag", frames[:1], options={"d": (0.1, 0, 0, 0, 0)}), "not undone"),
    }
    for bag, text in bad.values():
        _one_line(lambda b=bag: list(BagFrames(b)), text)


def test_tf_nan_non_rigid_and_missing(tmp_path: Path, frames) -> None:  # type: ignore[no-untyped-def]
    from .scene import LINK, OPTICAL, quaternion

    def tf(link_q):  # type: ignore[no-untyped-def]
        t = LINK[:3, 3]
        return [
            (START_NS, "base_link", "camera_link", np.r_[t, link_q]),
            (START_NS, "camera_link", "camera_color_optical_frame", OPTICAL),
        ]

    q = np.asarray(quaternion(LINK))
    nan = write_bag(tmp_path / "nan.bag", frames[:1], options={"tf": tf(q * np.nan)})
    _one_line(lambda: list(BagFrames(nan)), "finite numbers")
    scaled = write_bag(tmp_path / "scaled.bag", frames[:1], options={"tf": tf(q * 1.5)})
    _one_line(lambda: list(BagFrames(scaled)), "not rigid")
    good = write_bag(tmp_path / "good.bag", frames[:2], options={"tf": tf(q)})
    with BagFrames(good) as src:
        got = list(src)
    np.testing.assert_allclose(got[0].pose, POSE, atol=1e-12)
    with BagFrames(good, base_frame="world") as src:
        assert list(src) == [] and src.skipped()["no_transform"] == 2
        _one_line(lambda: (_ for _ in ()).throw(src.no_frame_error()), "to base frame 'world'")
    with BagFrames(good, base_frame="world", pose=POSE) as src:  # a pose file instead of /tf
        assert len(list(src)) == 2


def test_backwards_and_unpaired_are_counted(tmp_path: Path, frames) -> None:  # type: ignore[no-untyped-def]
    stamps = [START_NS, START_NS + PERIOD_NS, START_NS + PERIOD_NS // 2, START_NS + 3 * PERIOD_NS]
    bag = write_bag(tmp_path / "back.bag", frames[:4], options={"stamps": stamps})
    with BagFrames(bag) as src:
        got = list(src)
        skipped = src.skipped()
    assert [f.stamp_ns for f in got] == [stamps[0], stamps[1], stamps[3]]
    assert skipped["backwards_depth"] == 1 and skipped["backwards_color"] == 1
    late = write_bag(tmp_path / "late.bag", frames[:3], options={"color_offset_ns": 12_000_000})
    with BagFrames(late, slop=0.01) as src:
        assert list(src) == []
        assert src.skipped()["unpaired_depth"] == 3 and src.skipped()["unpaired_color"] == 3
    with BagFrames(late, slop=0.015) as src:
        assert len(list(src)) == 3


def test_cli_bad_input_exit_2_one_line(tmp_path: Path, run_cli, frames) -> None:  # type: ignore[no-untyped-def]
    bag = write_bag(tmp_path / "cam.bag", frames[:1])
    model = FIXTURES / "tiny-160.onnx"
    for args, text in (
        (["--bag", bag, "--decisions-bag", bag], "never writes over"),
        (["--bag", tmp_path / "none.bag"], "does not exist"),
        (["--bag", bag, "--frames", tmp_path], "exactly one of"),
        (["--bag", bag, "--rate", "-1"], "--rate"),
        (["--bag", bag, "--depth-topic", "/x"], "depth topic '/x' is not in the bag"),
    ):
        code, out, err = run_cli(["loop", model, "--backend", "ort-fp32", *args])
        assert code == 2, (args, out, err)
        assert text in err and "Traceback" not in err, err
