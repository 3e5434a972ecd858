"""``edgeq.ClosedLoop``: decide on the newest camera frame in the background, smoothed targets out.

The paper's closed loop (Ferraro et al. 2022, sec. 2.9 / 3.5): a Cartesian velocity controller
keeps following the best grasp pose that inference on the latest frame gives, the raw targets
smoothed so the motion has no jumps. What robot code writes::

    rt = edgeq.Runtime("fcn-160-4l.int8.onnx")
    with edgeq.ClosedLoop(rt, camera.read) as loop:      # source: newest (color, depth[, stamp])
        while running:
            d = loop.latest()                            # never blocks; None before the first
            if d is not None:
                controller.follow(d.smoothed.position, d.smoothed.angle_deg)
        print(loop.stats_text())

Two parts, each in its own module: the thread machinery (:mod:`edgeq.runtime.loop_threads`: a
*grabber* pulls frames from the source into a one-frame slot, a *worker* decides on the slot's
newest frame, a frame that arrives while the slot is full replaces it and is counted as dropped;
runs have generations, so ``stop()`` then ``start()`` never runs two grabbers on one source) and
the target choice (:mod:`edgeq.runtime.loop_target`: heightmap, runtime step, raw and smoothed
target). Without a source, :meth:`ClosedLoop.submit` fills the slot (e.g. from a ROS callback).
An error in the source, the runtime or the callback stops the loop and is raised again in the
caller by the next :meth:`latest` / :meth:`wait` / :meth:`stop`. Every frame is checked when it
is made (:class:`Frame`): a finite stamp, and for a camera frame intrinsics and pose refused as
``Runtime.step_camera`` refuses them. A camera frame that shows too little of the workspace
(:class:`edgeq.runtime.camera.EmptyFrame`: all NaN, all zero, a wrong pose or scale) is refused
like any runtime error: the loop stops and publishes no target for it, so a controller never
follows a decision made on nothing (``latest`` raises it; a caller that expects blind frames
catches it and starts the loop again).

While running, the loop owns the runtime (do not step it from another thread). Each decision
ignores the runtime's "no exact repeat" rule (``previous=None``): a still block must keep its
target. ``track="grasp"`` (the paper's) follows the best grasp even when a push scores higher;
``track="best"`` follows whatever primitive wins. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Mapping, Optional, Union

import numpy as np

from ..errors import EdgeqError
from .action import Action
from .bounds import MAX_STAMP, MAX_STATS_WINDOW, whole
from .filters import Smoothing
from .loop_stats import LoopStats, format_summary
from .loop_target import TRACK_MODES, Target, TargetChooser
from .loop_threads import LatestFrameThreads

__all__ = ["ClosedLoop", "Decision", "Frame", "Target", "TRACK_MODES", "as_frame"]

Clock = Callable[[], float]


def check_stamp(stamp: Any) -> float:
    """A frame stamp as a finite float (NaN or inf would freeze the smoothed target for good)."""
    try:
        t = float(stamp)
    except (TypeError, ValueError):
        raise EdgeqError(
            f"frame stamp {stamp!r} is not accepted; expected a finite number of seconds"
        ) from None
    if not math.isfinite(t) or abs(t) > MAX_STAMP:
        raise EdgeqError(
            f"frame stamp {stamp!r} is not accepted; expected finite seconds, |stamp| <= {MAX_STAMP:g}"
        )
    return t


@dataclass(frozen=True)
class Frame:
    """One observation: an RGB-D heightmap, or a camera frame when ``intrinsics``/``pose`` are set.

    ``stamp``: capture time in seconds on the loop's clock (``time.perf_counter`` by default; on
    Linux that clock is shared by all processes). ``meta`` travels to the decision untouched.
    ``depth_scale``: metres per depth unit of a camera frame (VPG's camera_depth_scale.txt).
    Checked when made: a finite stamp; a camera frame needs both intrinsics and pose, each
    refused as ``Runtime.step_camera`` refuses them, and a finite depth scale > 0.
    """

    color: np.ndarray
    depth: np.ndarray
    stamp: float
    intrinsics: Optional[np.ndarray] = None
    pose: Optional[np.ndarray] = None
    meta: Any = None
    depth_scale: float = 1.0

    def __post_init__(self) -> None:
        from .bounds import MAX_DEPTH_SCALE, finite
        from .camera import check_camera

        object.__setattr__(self, "stamp", check_stamp(self.stamp))
        if self.intrinsics is not None or self.pose is not None:
            if self.intrinsics is None or self.pose is None:
                raise EdgeqError(
                    "a camera frame needs both intrinsics (3x3) and pose (4x4); one of them is missing"
                )
            check_camera(self.intrinsics, self.pose)
            finite(
                "depth_scale",
                self.depth_scale,
                0.0,
                MAX_DEPTH_SCALE,
                lo_open=True,
                unit="metres per depth unit",
            )


@dataclass(frozen=True)
class Decision:
    """One decision of the loop: raw and smoothed target, the runtime's action, its times."""

    index: int
    raw: Target
    smoothed: Target
    action: Action  # the runtime's answer (best over both primitives)
    stamp: float  # frame capture
    taken: float  # the worker took the frame
    ready: float  # the target was published
    frame_number: int  # 1-based count of frames the loop received
    meta: Any = None

    @property
    def age(self) -> float:
        """Seconds from capture to target ready."""
        return self.ready - self.stamp


def as_frame(item: Any, clock: Clock) -> Frame:
    """A source item as a :class:`Frame`: a Frame, ``(color, depth)`` (stamped now) or
    ``(color, depth, stamp)``."""
    if isinstance(item, Frame):
        return item
    if isinstance(item, tuple) and len(item) in (2, 3):
        stamp = item[2] if len(item) == 3 else clock()
        return Frame(item[0], item[1], stamp)
    raise EdgeqError(
        f"frame source gave {type(item).__name__}; expected an edgeq Frame, (color, depth) or "
        "(color, depth, stamp)"
    )


class ClosedLoop:
    """Background decisions on the newest frame, smoothed targets, loop figures."""

    def __init__(
        self,
        runtime: Any,
        source: Union[Callable[[], Any], Iterable[Any], None] = None,
        *,
        track: str = "grasp",
        smoothing: Union[Smoothing, Mapping[str, Any], None] = None,
        callback: Optional[Callable[[Decision], None]] = None,
        clock: Clock = time.perf_counter,
        stats_window: int = 1000,
    ) -> None:
        if track not in TRACK_MODES:
            raise EdgeqError(f"track '{track}' is not accepted; valid: {', '.join(TRACK_MODES)}")
        if source is not None and not callable(source) and not hasattr(source, "__next__"):
            if not hasattr(source, "__iter__"):
                raise EdgeqError(f"frame source {type(source).__name__} is neither callable nor iterable")
            source = iter(source)
        if not callable(clock):
            raise EdgeqError(f"clock {clock!r} is not accepted; expected a function returning seconds")
        self.runtime = runtime
        self.source = source
        self.track = track
        self.smoothing = Smoothing.resolve(_spec_smoothing(runtime), smoothing)
        self.callback = callback
        self.clock = clock
        self.stats = LoopStats(whole("stats_window", stats_window, 1, MAX_STATS_WINDOW, "decisions"))
        self._chooser = TargetChooser(runtime, track, self.smoothing)
        self._threads = LatestFrameThreads(
            source, lambda item: as_frame(item, self.clock), self._decide, self.stats, clock, self._on_start
        )

    # -- lifetime -------------------------------------------------------------------------------
    def start(self, timeout: float = 5.0) -> ClosedLoop:
        """Start the threads (again after :meth:`stop`: figures, filter and last target restart).

        Refuses while running, and when the previous run's grabber is still blocked in the
        source's read after ``timeout`` seconds (a second grabber on one source is never started)."""
        self._threads.start(timeout)
        return self

    def _on_start(self) -> None:
        self._chooser.reset()
        self.stats.reset()
        self.stats.started_at = self.clock()

    def stop(self, timeout: float = 5.0, raise_error: bool = True) -> None:
        """Stop and join the threads; re-raises a worker error not yet raised in the caller.

        A source blocked in its own read is left to finish in its daemon thread after ``timeout``;
        what it returns then is dropped (its run is over).
        """
        self._threads.stop(timeout)
        if raise_error:
            self._threads.raise_error(once=True)

    def __enter__(self) -> ClosedLoop:
        return self.start()

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.stop(raise_error=exc_type is None)

    @property
    def running(self) -> bool:
        """True while the worker runs (False after stop, an error or the end of the source)."""
        return self._threads.running

    # -- input ----------------------------------------------------------------------------------
    def submit(
        self,
        color: Any,
        depth: Any = None,
        stamp: Optional[float] = None,
        intrinsics: Optional[np.ndarray] = None,
        pose: Optional[np.ndarray] = None,
        meta: Any = None,
        depth_scale: float = 1.0,
    ) -> None:
        """Hand the loop a new frame (a :class:`Frame`, or its fields); replaces one not yet taken.
        A bad frame (stamp, intrinsics, pose) is refused here, in the caller, in one line."""
        if self.source is not None:
            raise EdgeqError("this ClosedLoop reads its own source; submit() is for a loop built without one")
        self._threads.raise_error()
        frame = (
            color
            if isinstance(color, Frame)
            else Frame(
                color, depth, self.clock() if stamp is None else stamp, intrinsics, pose, meta, depth_scale
            )
        )
        self._threads.put(frame)

    # -- the worker -----------------------------------------------------------------------------
    def _decide(self, frame: Frame, number: int) -> Decision:
        taken = self.clock()
        action, raw, smoothed = self._chooser(frame)
        ready = self.clock()
        with self._threads.cond:
            index = self.stats.decisions
            self.stats.decided(frame.stamp, taken, ready)
            d = Decision(index, raw, smoothed, action, frame.stamp, taken, ready, number, frame.meta)
            self._threads.publish(d)
        if self.callback is not None:
            self.callback(d)
        return d

    # -- output ---------------------------------------------------------------------------------
    def latest(self) -> Optional[Decision]:
        """The newest decision, or None before the first; never blocks. Raises a worker error."""
        self._threads.raise_error()
        return self._threads.latest

    @property
    def target(self) -> Optional[Target]:
        """The newest smoothed target (None before the first decision)."""
        d = self.latest()
        return None if d is None else d.smoothed

    @property
    def raw_target(self) -> Optional[Target]:
        d = self.latest()
        return None if d is None else d.raw

    def wait(self, timeout: Optional[float] = None, after: Optional[int] = None) -> Optional[Decision]:
        """Block until a decision newer than index ``after`` (default: the current newest) exists.

        Returns it, or None on timeout, after :meth:`stop`, or when the loop ended without one.
        Raises a worker error, and an :class:`EdgeqError` before the first :meth:`start`.
        """
        return self._threads.wait(timeout, after)

    def join(self, timeout: Optional[float] = None) -> bool:
        """Wait for the source to end and its last frame to be decided; True when it did."""
        return self._threads.join(timeout)

    def stats_dict(self) -> Dict[str, Any]:
        """The loop's figures (``loop_stats``) with the runtime's per-stage timings under ``stages``."""
        stages = _stages(self.runtime)
        with self._threads.cond:
            return self.stats.summary(stages)

    def stats_text(self) -> str:
        return format_summary(self.stats_dict())


def _spec_smoothing(runtime: Any) -> Optional[Mapping[str, Any]]:
    """``spec.extra["closed_loop"]["smoothing"]`` of the runtime's model, when it has one."""
    extra = getattr(getattr(runtime, "spec", None), "extra", None)
    if not isinstance(extra, Mapping):
        return None
    layer = extra.get("closed_loop", {})
    if not isinstance(layer, Mapping):
        raise EdgeqError(f"model spec extra 'closed_loop' must be a mapping, got {type(layer).__name__}")
    return layer.get("smoothing")


def _stages(runtime: Any) -> Optional[Dict[str, Any]]:
    """The runtime's per-stage timings (its StepTimer is safe to read while the worker steps)."""
    stats = getattr(runtime, "stats", None)
    return {k: v.to_dict() for k, v in stats.items()} if isinstance(stats, dict) else None
