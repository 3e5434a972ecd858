"""Camera frames from an Intel RealSense (VPG's real-robot camera is a D415), over ``pyrealsense2``.

A camera (its serial, or ``any``) or a RealSense ``.bag`` recording (played back by librealsense,
not in real time, to its end) streams depth (z16) and colour (rgb8) at the chosen size and rate;
each frameset is aligned to colour with ``rs.align`` (``align=False``: the depth is registered
already), and :func:`camera_frame` turns it into a :class:`~edgeq.robot.bag.CameraFrame`:

- depth in metres = the device's units (``depth_frame.get_units()``, read from every frame,
  never assumed) x ``depth_scale`` (VPG's ``camera_depth_scale.txt``; 1 without it), 0 = no
  reading -> NaN;
- intrinsics from the stream profile of the frame the depth is in (colour after alignment):
  ``fx, fy, ppx, ppy``; a nonzero distortion is refused as for a ``CameraInfo``
  (:func:`edgeq.robot.messages.camera_matrix`);
- the pose from a file (VPG's ``camera_pose.txt``): librealsense knows no robot.

:class:`RealSenseFrames` also takes ``framesets``, a function returning the next frameset (a
``rs.syncer`` fed by an ``rs.software_device``), which is how it is tested without a camera.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, Callable, Dict, Iterator, Optional

import numpy as np

from ..errors import EdgeqError, first_line
from ..fileio import shown
from . import messages as m
from . import require
from .bag import CameraFrame


def _rs() -> Any:
    return require("pyrealsense2", "the RealSense camera (edgeq loop --realsense)")


def intrinsics_matrix(intr: Any) -> np.ndarray:
    """An ``rs.intrinsics`` as the 3x3 ``K``; nonzero distortion refused (one line)."""
    info = SimpleNamespace(
        k=[intr.fx, 0.0, intr.ppx, 0.0, intr.fy, intr.ppy, 0.0, 0.0, 1.0],
        d=list(intr.coeffs),
        distortion_model=str(intr.model).split(".")[-1],
    )
    return m.camera_matrix(info)


def camera_frame(
    frameset: Any, pose: np.ndarray, depth_scale: float, index: int, align: Any = None
) -> Optional[CameraFrame]:
    """One frameset as a camera frame (module docstring); None when it lacks depth or colour."""
    rs = _rs()
    fs = align.process(frameset) if align is not None else frameset
    depth, color = fs.get_depth_frame(), fs.get_color_frame()
    if not depth or not color:
        return None
    z = np.asanyarray(depth.get_data())
    if z.dtype != np.uint16:
        raise EdgeqError(f"RealSense depth frame is {z.dtype}; expected z16 (uint16 device units)")
    metres = z.astype(np.float32) * np.float32(depth.get_units() * depth_scale)
    metres[z == 0] = np.nan
    rgb = np.asanyarray(color.get_data())
    fmt = color.profile.format()
    if fmt in (rs.format.bgr8, rs.format.bgra8):
        rgb = rgb[:, :, 2::-1]
    elif fmt in (rs.format.rgba8,):
        rgb = rgb[:, :, :3]
    elif fmt != rs.format.rgb8:
        raise EdgeqError(
            f"RealSense colour format {fmt} is not accepted; expected rgb8, bgr8, rgba8 or bgra8"
        )
    rgb = np.ascontiguousarray(rgb)
    if rgb.shape[:2] != metres.shape:
        raise EdgeqError(
            f"RealSense colour {rgb.shape[1]}x{rgb.shape[0]} and depth {metres.shape[1]}x{metres.shape[0]} "
            "differ in size; align depth to colour (align=True)"
        )
    k = intrinsics_matrix(
        (depth if align is None else color).profile.as_video_stream_profile().get_intrinsics()
    )
    stamp = int(round(depth.get_timestamp() * 1e6))  # device ms -> ns
    return CameraFrame(index, stamp, rgb, metres, k, pose)


class RealSenseFrames:
    """Frames of a RealSense camera or recording (module docstring); iterate once."""

    def __init__(
        self,
        source: str,
        pose: np.ndarray,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        depth_scale: float = 1.0,
        align: bool = True,
        framesets: Optional[Callable[[], Any]] = None,
        timeout_ms: int = 5000,
    ) -> None:
        from .poses import check_rigid

        rs = _rs()
        self.source, self.pose = str(source), check_rigid(np.asarray(pose, dtype=np.float64), "camera pose")
        if not (isinstance(depth_scale, (int, float)) and 0 < depth_scale <= 1e3):
            raise EdgeqError(f"depth_scale {depth_scale!r} is not accepted; expected a number in (0, 1000]")
        for name, v, hi in (("width", width, 4096), ("height", height, 4096), ("fps", fps, 1000)):
            if not isinstance(v, int) or not 0 < v <= hi:
                raise EdgeqError(f"RealSense {name} {v!r} is not accepted; expected 1 .. {hi}")
        self.depth_scale, self.timeout_ms = float(depth_scale), int(timeout_ms)
        self.align = rs.align(rs.stream.color) if align else None
        self.pipeline = None
        self.counts: Dict[str, int] = {"incomplete": 0}
        self._file = self.source.lower().endswith(".bag")
        if framesets is not None:
            self._next = framesets
            return
        cfg = rs.config()
        if self._file:
            cfg.enable_device_from_file(self.source, repeat_playback=False)
        else:
            serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not serials or (self.source != "any" and self.source not in serials):
                found = ", ".join(serials) or "none"
                raise EdgeqError(f"RealSense {shown(self.source)} is not connected; connected: {found}")
            if self.source != "any":
                cfg.enable_device(self.source)
            cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
            cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipeline = rs.pipeline()
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as e:
            raise EdgeqError(f"RealSense {shown(self.source)} cannot start: {first_line(e)}") from None
        if self._file:
            profile.get_device().as_playback().set_real_time(False)
        self._next = self._wait

    def _wait(self) -> Any:
        ok, fs = self.pipeline.try_wait_for_frames(self.timeout_ms)
        if not ok:
            if self._file:
                return None  # the recording's end
            raise EdgeqError(f"no frames from RealSense {shown(self.source)} within {self.timeout_ms} ms")
        return fs

    def __iter__(self) -> Iterator[CameraFrame]:
        index = 0
        while True:
            fs = self._next()
            if fs is None:
                return
            frame = camera_frame(fs, self.pose, self.depth_scale, index, self.align)
            if frame is None:
                self.counts["incomplete"] += 1
                continue
            index += 1
            yield frame

    def skipped(self) -> Dict[str, int]:
        return dict(self.counts)

    def describe(self) -> Dict[str, Any]:
        return {
            "source": self.source,
            "aligned": self.align is not None,
            "depth_scale_file": self.depth_scale,
        }

    def close(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None

    def __enter__(self) -> RealSenseFrames:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
