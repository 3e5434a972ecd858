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

Threads: a *grabber* pulls frames from the source (a callable or an iterator that blocks until
the camera's next frame) into a one-frame slot; a *worker* takes the slot's frame, runs the
runtime and publishes a :class:`Decision`. A frame that arrives while the slot is still full
replaces it: the replaced one is dropped and counted, so the worker always decides on the newest
frame and never falls behind the camera. Without a source, :meth:`ClosedLoop.submit` fills the
slot (e.g. from a ROS callback). An error in the source, the runtime or the callback stops the
loop and is raised again in the caller by the next :meth:`latest` / :meth:`wait` / :meth:`stop`.

While running, the loop owns the runtime (do not step it from another thread). Each decision
ignores the runtime's "no exact repeat" rule (``previous=None``): a still block must keep its
target. ``track="grasp"`` (the paper's) follows the best grasp even when a push scores higher;
``track="best"`` follows whatever primitive wins. Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Mapping, Optional, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from .action import Action
from .filters import Smoothing, TargetFilter
from .loop_stats import LoopStats, format_summary

Clock = Callable[[], float]
TRACK_MODES = ("grasp", "best")


@dataclass(frozen=True)
class Frame:
    """One observation: an RGB-D heightmap, or a camera frame when ``intrinsics``/``pose`` are set.

    ``stamp``: capture time in seconds on the loop's clock (``time.perf_counter`` by default; on
    Linux that clock is shared by all processes). ``meta`` travels to the decision untouched.
    """

    color: np.ndarray
    depth: np.ndarray
    stamp: float
    intrinsics: Optional[np.ndarray] = None
    pose: Optional[np.ndarray] = None
    meta: Any = None


@dataclass(frozen=True)
class Target:
    """What a controller follows: robot-frame position (m), angle (deg), primitive, Q value."""

    position: Tuple[float, float, float]
    angle_deg: float
    primitive: str
    q: float
    stamp: float  # capture time of the frame it was decided on

    def to_dict(self) -> Dict[str, Any]:
        return {"position": list(self.position), "angle_deg": self.angle_deg, "primitive": self.primitive,
                "q": self.q, "stamp": self.stamp}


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
    """A source item as a :class:`Frame`: a Frame, ``(color, depth)`` (stamped now) or ``(color, depth, stamp)``."""
    if isinstance(item, Frame):
        return item
    if isinstance(item, tuple) and len(item) in (2, 3):
        stamp = float(item[2]) if len(item) == 3 else clock()
        return Frame(item[0], item[1], stamp)
    raise EdgeqError(
        f"frame source gave {type(item).__name__}; expected an edgeq Frame, (color, depth) or (color, depth, stamp)"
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
        self.runtime = runtime
        self.source = source
        self.track = track
        spec_layer = _spec_smoothing(runtime)
        self.smoothing = Smoothing.resolve(spec_layer, smoothing)
        self.callback = callback
        self.clock = clock
        self.stats = LoopStats(stats_window)
        self._filter = TargetFilter(self.smoothing)
        self._cond = threading.Condition()
        self._threads: Tuple[threading.Thread, ...] = ()
        self._stop = threading.Event()
        self._pending: Optional[Tuple[Frame, int]] = None
        self._latest: Optional[Decision] = None
        self._error: Optional[BaseException] = None
        self._error_raised = False
        self._source_done = False
        self._running = False

    # -- lifetime -------------------------------------------------------------------------------
    def start(self) -> ClosedLoop:
        """Start the threads (again after :meth:`stop`: figures, filter and last target restart)."""
        with self._cond:
            if self._running:
                raise EdgeqError("this ClosedLoop is already running; stop() it before start()")
            self._stop.clear()
            self._pending, self._latest, self._error, self._error_raised = None, None, None, False
            self._source_done = False
            self._filter.reset()
            self.stats.reset()
            self.stats.started_at = self.clock()
            self._running = True
        threads = [threading.Thread(target=self._work, name="edgeq-loop-worker", daemon=True)]
        if self.source is not None:
            threads.append(threading.Thread(target=self._grab, name="edgeq-loop-grabber", daemon=True))
        self._threads = tuple(threads)
        for t in threads:
            t.start()
        return self

    def stop(self, timeout: float = 5.0, raise_error: bool = True) -> None:
        """Stop and join the threads; re-raises a worker error not yet raised in the caller.

        A source blocked in its own read is left to finish in its daemon thread after ``timeout``.
        """
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout)
        self._threads = ()
        with self._cond:
            self._running = False
        if raise_error:
            self._raise(once=True)

    def __enter__(self) -> ClosedLoop:
        return self.start()

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.stop(raise_error=exc_type is None)

    @property
    def running(self) -> bool:
        """True while the worker runs (False after stop, an error or the end of the source)."""
        return self._running and not self._stop.is_set() and any(t.is_alive() for t in self._threads)

    # -- input ----------------------------------------------------------------------------------
    def submit(self, color: Any, depth: Any = None, stamp: Optional[float] = None,
               intrinsics: Optional[np.ndarray] = None, pose: Optional[np.ndarray] = None, meta: Any = None) -> None:
        """Hand the loop a new frame (a :class:`Frame`, or its fields); replaces one not yet taken."""
        if self.source is not None:
            raise EdgeqError("this ClosedLoop reads its own source; submit() is for a loop built without one")
        self._raise()
        frame = color if isinstance(color, Frame) else Frame(
            color, depth, self.clock() if stamp is None else float(stamp), intrinsics, pose, meta)
        self._put(frame)

    def _put(self, frame: Frame) -> None:
        with self._cond:
            replaced = self._pending is not None
            self.stats.frame_arrived(self.clock(), replaced)
            self._pending = (frame, self.stats.frames)
            self._cond.notify_all()

    def _grab(self) -> None:
        src = self.source
        try:
            while not self._stop.is_set():
                try:
                    item = next(src) if hasattr(src, "__next__") else src()  # type: ignore[operator,arg-type]
                except StopIteration:
                    item = None
                if item is None:  # the source ended (an exhausted iterator, a callable's None)
                    break
                self._put(as_frame(item, self.clock))
        except BaseException as e:  # noqa: BLE001 - handed to the caller, never swallowed
            self._fail(e)
        finally:
            with self._cond:
                self._source_done = True
                self._cond.notify_all()

    # -- the worker -----------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            while True:
                with self._cond:
                    while self._pending is None and not self._stop.is_set() and not self._source_done:
                        self._cond.wait()
                    if self._stop.is_set() or self._pending is None:
                        return
                    frame, number = self._pending
                    self._pending = None
                decision = self._decide(frame, number)
                if self.callback is not None:
                    self.callback(decision)
        except BaseException as e:  # noqa: BLE001 - handed to the caller, never swallowed
            self._fail(e)
        finally:
            with self._cond:
                self._cond.notify_all()  # wake wait() callers: the loop ended

    def _decide(self, frame: Frame, number: int) -> Decision:
        taken = self.clock()
        color, depth = frame.color, frame.depth
        if frame.intrinsics is not None or frame.pose is not None:
            color, depth = self._heightmap(frame)
        action = self.runtime.step(color, depth, previous=None)
        raw = self._raw_target(action, depth, frame.stamp)
        pos, ang = self._filter(raw.position, raw.angle_deg, frame.stamp)
        smoothed = Target(pos, ang, raw.primitive, raw.q, frame.stamp)
        ready = self.clock()
        with self._cond:
            index = self.stats.decisions
            self.stats.decided(frame.stamp, taken, ready)
            d = Decision(index, raw, smoothed, action, frame.stamp, taken, ready, number, frame.meta)
            self._latest = d
            self._cond.notify_all()
        return d

    def _heightmap(self, frame: Frame) -> Tuple[np.ndarray, np.ndarray]:
        """A camera frame's heightmap (what ``Runtime.step_camera`` builds), kept for the target's z."""
        from .camera import from_rgbd

        if frame.intrinsics is None or frame.pose is None:
            raise EdgeqError("a camera frame needs both intrinsics (3x3) and pose (4x4); one of them is missing")
        spec = self.runtime.spec
        color, depth = from_rgbd(frame.color, frame.depth, frame.intrinsics, frame.pose, spec.workspace, spec.resolution)
        if depth.shape != tuple(spec.heightmap_size):
            raise EdgeqError(f"workspace {spec.workspace} at {spec.resolution} m/px gives a {depth.shape} heightmap; "
                             f"the model expects {tuple(spec.heightmap_size)}")
        return color, depth

    def _raw_target(self, action: Action, depth: np.ndarray, stamp: float) -> Target:
        if self.track == "grasp" and action.primitive != "grasp":
            post = self.runtime.postprocessor
            key, q = post.best(self.runtime.last_coarse[1:2])  # the grasp maps only
            action = post.action((1,) + tuple(key[1:]), q, depth)
        angle = float(action.angle_deg) % self.smoothing.angle_period
        return Target(tuple(float(v) for v in action.position), angle, action.primitive, float(action.q), stamp)  # type: ignore[arg-type]

    # -- errors ---------------------------------------------------------------------------------
    def _fail(self, e: BaseException) -> None:
        with self._cond:
            if self._error is None:
                self._error = e
            self._stop.set()
            self._cond.notify_all()

    def _raise(self, once: bool = False) -> None:
        e = self._error
        if e is None or (once and self._error_raised):
            return
        self._error_raised = True
        raise e

    # -- output ---------------------------------------------------------------------------------
    def latest(self) -> Optional[Decision]:
        """The newest decision, or None before the first; never blocks. Raises a worker error."""
        self._raise()
        return self._latest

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

        Returns it, or None on timeout or when the loop ended without one. Raises a worker error.
        """
        with self._cond:
            last = self._latest.index if self._latest is not None else -1
            want = last if after is None else after
            deadline = None if timeout is None else time.monotonic() + timeout
            while self._error is None and (self._latest is None or self._latest.index <= want):
                if self._stop.is_set() or (self._source_done and self._pending is None and not self._worker_busy()):
                    break
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._cond.wait(left if left is not None else 0.1)
        self._raise()
        d = self._latest
        return d if d is not None and d.index > want else None

    def _worker_busy(self) -> bool:
        return bool(self._threads) and self._threads[0].is_alive()

    def join(self, timeout: Optional[float] = None) -> bool:
        """Wait for the source to end and its last frame to be decided; True when it did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        self._raise()
        return not any(t.is_alive() for t in self._threads)

    def stats_dict(self) -> Dict[str, Any]:
        """The loop's figures (``loop_stats``) with the runtime's per-stage timings under ``stages``."""
        stages = _stages(self.runtime)
        with self._cond:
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
