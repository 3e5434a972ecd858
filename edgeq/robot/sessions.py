"""One call per source for ``edgeq loop``: a bag or a RealSense replayed through the loop, recorded.

:func:`run_bag` opens the bag (:class:`~edgeq.robot.bag.BagFrames`), runs
:func:`edgeq.robot.replay.run` with an MCAP recorder when asked, writes the decisions bag beside
the input when asked, and returns the report with the topics, the source's skips and the paths
written. :func:`run_realsense` does the same on :class:`~edgeq.robot.realsense.RealSenseFrames`.
The CLI stays a list of options over these.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any, Dict, Optional

from ..errors import EdgeqError
from ..fileio import shown

if TYPE_CHECKING:
    from .replay import ReplayOptions


def _check_model(runtime: Any) -> None:
    """The model's heightmap is what its workspace at its resolution gives (else no camera frame fits)."""
    from ..runtime.camera import heightmap_shape

    s = runtime.spec
    shape = heightmap_shape(s.workspace, s.resolution)
    if shape != tuple(s.heightmap_size):
        raise EdgeqError(
            f"workspace {s.workspace} at {s.resolution} m/px gives a {shape} heightmap; "
            f"the model expects {tuple(s.heightmap_size)}"
        )


def _replay(
    runtime: Any, frames: Any, options: ReplayOptions, record: Any, base_frame: str, progress: Any
) -> Dict[str, Any]:
    from .record import McapRecorder
    from .replay import run

    _check_model(runtime)
    with contextlib.ExitStack() as stack:
        sink = stack.enter_context(McapRecorder(record, base_frame)) if record is not None else None
        report = run(runtime, frames, options, sink=sink, progress=progress)
        if not report["decisions"] and hasattr(frames, "no_frame_error"):
            raise frames.no_frame_error()
    if record is not None:
        report["recording"] = str(record)
    return report


def run_bag(
    runtime: Any,
    bag: Any,
    rate: Optional[float] = None,
    record: Any = None,
    decisions_bag: Any = None,
    limit: Optional[int] = None,
    progress: Any = None,
    track: str = "best",
    **frames_options: Any,
) -> Dict[str, Any]:
    """Replay ``bag`` (see :class:`~edgeq.robot.bag.BagFrames` for ``frames_options``)."""
    from .bag import BagFrames
    from .record import write_decisions_bag
    from .replay import ReplayOptions

    base = frames_options.get("base_frame", "base_link")
    with BagFrames(bag, **frames_options) as frames:
        options = ReplayOptions(rate=rate, track=track, limit=limit)
        report = _replay(runtime, frames, options, record, base, progress)
        report["bag"] = str(bag)
        report["topics"] = frames.topics()
        report["skipped"] = frames.skipped()
    if decisions_bag is not None:
        report["decisions_bag"] = str(write_decisions_bag(bag, decisions_bag, report["decisions"], base))
    return report


def run_realsense(
    runtime: Any,
    source: str,
    pose: Any,
    rate: Optional[float] = 1.0,
    record: Any = None,
    limit: Optional[int] = None,
    progress: Any = None,
    track: str = "best",
    **camera_options: Any,
) -> Dict[str, Any]:
    """Decide on a RealSense camera (serial, ``any``) or a RealSense ``.bag`` recording."""
    from .realsense import RealSenseFrames
    from .replay import ReplayOptions

    if pose is None:
        raise EdgeqError(f"--realsense {shown(source)} needs the camera pose (VPG's camera_pose.txt)")
    with RealSenseFrames(source, pose=pose, **camera_options) as frames:
        options = ReplayOptions(rate=rate, track=track, limit=limit)
        report = _replay(runtime, frames, options, record, "base_link", progress)
        report["realsense"] = frames.describe()
        report["skipped"] = frames.skipped()
    return report
