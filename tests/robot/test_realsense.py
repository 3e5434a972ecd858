"""The RealSense source without a camera: frames injected through ``rs.software_device``.

A software device with a depth sensor (z16, depth units 0.0001 m: not the D415's 0.001, so a
scale that is assumed instead of read fails) and a colour sensor (rgb8), both with the
simulator camera's intrinsics. The frames (simulator depth in those units) go through a
``rs.syncer``; the source's frames must be the injected arrays times the units (x VPG's depth
scale file), with librealsense's intrinsics, and decide as ``Runtime.step_camera`` on the same
arrays. With ``rs.align`` on (the colour and depth streams share intrinsics, identity
extrinsics) each aligned depth pixel is the injected depth of that pixel or of a neighbour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from decisions import assert_same_decision

from edgeq.errors import EdgeqError

from .scene import POSE, H, K, W

try:
    import pyrealsense2 as rs
except ModuleNotFoundError:
    pytest.skip("pyrealsense2 is not installed (pip install 'edgeq[ros]')", allow_module_level=True)
except ImportError as e:  # installed, but the system's libusb-1.0 is missing: `make setup-ros` installs it
    pytest.skip(f"pyrealsense2 cannot load ({e}): run `make setup-ros`", allow_module_level=True)

UNITS = 0.0001


class Injector:
    """A software device streaming given (colour, depth units) frames into a syncer."""

    def __init__(self, frames) -> None:  # type: ignore[no-untyped-def]
        self.frames, self.i, self.keep = frames, 0, []
        self.dev = rs.software_device()
        self.ds, self.cs = self.dev.add_sensor("Depth"), self.dev.add_sensor("Color")
        self.dp = self.ds.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16))
        self.cp = self.cs.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8))
        self.ds.add_read_only_option(rs.option.depth_units, UNITS)
        ex = rs.extrinsics()
        ex.rotation, ex.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        self.dp.register_extrinsics_to(self.cp, ex)
        self.dev.create_matcher(rs.matchers.default)
        self.sync = rs.syncer()
        self.ds.open(self.dp)
        self.cs.open(self.cp)
        self.ds.start(self.sync)
        self.cs.start(self.sync)

    @staticmethod
    def _stream(kind, uid: int, bpp: int, fmt):  # type: ignore[no-untyped-def]
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy = W, H, K[0, 0], K[1, 1]
        intr.ppx, intr.ppy, intr.model, intr.coeffs = K[0, 2], K[1, 2], rs.distortion.none, [0.0] * 5
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps, v.bpp, v.fmt = kind, 0, uid, W, H, 30, bpp, fmt
        v.intrinsics = intr
        return v

    def __call__(self):  # type: ignore[no-untyped-def]
        if self.i >= len(self.frames):
            return None
        color, units = self.frames[self.i]
        for sensor, prof, arr, bpp in ((self.ds, self.dp, units, 2), (self.cs, self.cp, color, 3)):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(arr).tobytes()
            self.keep.append(f.pixels)
            f.bpp, f.stride, f.timestamp = bpp, W * bpp, self.i * 33.3
            f.domain, f.frame_number, f.profile = (
                rs.timestamp_domain.hardware_clock,
                self.i,
                prof.as_video_stream_profile(),
            )
            if bpp == 2:
                f.depth_units = UNITS
            sensor.on_video_frame(f)
        self.i += 1
        return self.sync.wait_for_frames(5000)

    def close(self) -> None:
        for s in (self.ds, self.cs):
            s.stop()
            s.close()


def _units(frames):  # type: ignore[no-untyped-def]
    return [(c, np.where(np.isfinite(d), np.rint(d / UNITS), 0).astype(np.uint16)) for c, d in frames]


def test_injected_frames_decide_as_step_camera(rt, frames, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from edgeq.robot.realsense import RealSenseFrames
    from edgeq.robot.replay import run

    raw = _units(frames[:4])
    inj = Injector(raw)
    try:
        src = RealSenseFrames("software", POSE, depth_scale=1.02, align=False, framesets=inj)
        got = list(src)
    finally:
        inj.close()
    assert (
        len(got) + src.skipped()["incomplete"] == 4 and len(got) >= 3
    )  # the syncer's first set may lack depth
    for f in got:
        color, units = raw[-len(got) :][f.index] if len(got) < 4 else raw[f.index]
        want = units.astype(np.float32) * np.float32(
            UNITS * 1.02
        )  # units read from the frame, times the file's scale
        want[units == 0] = np.nan
        np.testing.assert_allclose(f.depth, want, rtol=1e-6)  # librealsense's float units: 1e-4 as float32
        np.testing.assert_array_equal(f.color, color)
        np.testing.assert_allclose(f.intrinsics, K, rtol=1e-6)  # float32 in rs.intrinsics
    inj = Injector(raw)
    try:
        report = run(rt, RealSenseFrames("software", POSE, depth_scale=1.02, align=False, framesets=inj))
    finally:
        inj.close()
    for rec, f in zip(report["decisions"], got):
        rt.step_camera(f.color, f.depth, f.intrinsics, POSE, previous=None)
        assert_same_decision(rec["key"], rt.last_q, error=0.0)


def test_align_to_colour_keeps_the_depth_where_it_maps(frames) -> None:  # type: ignore[no-untyped-def]
    from edgeq.robot.realsense import RealSenseFrames

    raw = _units(frames[:3])
    inj = Injector(raw)
    try:
        got = list(RealSenseFrames("software", POSE, align=True, framesets=inj))
    finally:
        inj.close()
    assert got
    for f in got:
        units = raw[f.index + 3 - len(got)][1] if len(got) < 3 else raw[f.index][1]
        metres = np.pad(units.astype(np.float64) * UNITS, 1, mode="edge")
        shifts = np.stack(
            [metres[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
        )
        kept = np.isfinite(f.depth)
        assert kept.mean() > 0.9
        # rs.align reprojects each depth pixel; with equal intrinsics and identity extrinsics it lands on
        # itself or a neighbour (sub-pixel rounding): its value lies within its 3x3 neighbourhood's
        lo, hi = shifts.min(axis=0)[kept] - 1e-6, shifts.max(axis=0)[kept] + 1e-6
        assert ((f.depth[kept] >= lo) & (f.depth[kept] <= hi)).all()


def test_bad_realsense_input() -> None:
    from edgeq.robot.realsense import RealSenseFrames, intrinsics_matrix

    with pytest.raises(EdgeqError, match="not connected; connected: "):
        RealSenseFrames("123456789", POSE)
    mirror = POSE.copy()
    mirror[:3, 0] *= -1
    with pytest.raises(EdgeqError, match="reflection"):
        RealSenseFrames("any", mirror, framesets=lambda: None)
    intr = rs.intrinsics()
    intr.fx, intr.fy, intr.ppx, intr.ppy = 600.0, 600.0, 320.0, 240.0
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.1, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(EdgeqError, match="not undone"):
        intrinsics_matrix(intr)


def test_cli_realsense_without_a_camera_is_one_line(tmp_path: Path, run_cli) -> None:  # type: ignore[no-untyped-def]
    from .conftest import FIXTURES

    pose = tmp_path / "camera_pose.txt"
    pose.write_text("\n".join(" ".join(str(v) for v in row) for row in POSE))
    model = FIXTURES / "tiny-160.onnx"
    code, _, err = run_cli(["loop", model, "--backend", "ort-fp32", "--realsense", "any", "--pose", pose])
    assert code == 2 and "RealSense 'any' is not connected" in err and "Traceback" not in err, err
    code, _, err = run_cli(["loop", model, "--backend", "ort-fp32", "--realsense", "any"])
    assert code == 2 and "needs the camera pose" in err, err
