"""The thread machinery of :class:`edgeq.ClosedLoop`: a grabber, a one-frame slot, a worker.

A *grabber* pulls items from the source (a callable or an iterator that blocks until the
camera's next frame) into a one-frame slot; a *worker* takes the slot's frame and calls
``decide(frame, number)``. A frame that arrives while the slot is still full replaces it: the
replaced one is dropped and counted, so the worker always decides on the newest frame. Without a
source, :meth:`LatestFrameThreads.put` fills the slot. An error in the source or in ``decide`` stops
the threads and is kept for the caller (:meth:`raise_error`).

Lifecycle rules (each tested in ``tests/runtime/test_closed_loop.py``):

- every run has a generation number; a thread of an earlier run that wakes up late (a source
  that returned after ``stop()`` gave up joining it) sees that its run is over and leaves
  without touching the slot or the figures;
- ``start()`` after ``stop()`` first joins the previous run's threads; if the previous grabber is
  still blocked in the source's read, ``start()`` refuses in one line rather than run a second
  grabber on the same source (two readers of one camera);
- ``wait()`` before the first ``start()`` raises, and after ``stop()`` returns at once: it never
  waits on threads that do not run.

Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, List, Optional, Tuple

from ..errors import EdgeqError
from .loop_stats import LoopStats

Clock = Callable[[], float]


class LatestFrameThreads:
    """Grabber + worker on the newest frame; ``decide(frame, number) -> decision`` does the work."""

    def __init__(
        self,
        source: Any,
        to_frame: Callable[[Any], Any],
        decide: Callable[[Any, int], Any],
        stats: LoopStats,
        clock: Clock,
        on_start: Callable[[], None],
    ) -> None:
        self.source = source
        self.to_frame = to_frame
        self.decide = decide
        self.stats = stats
        self.clock = clock
        self.on_start = on_start
        self.cond = threading.Condition()
        self._life = threading.Lock()  # start() / stop() one at a time
        self._threads: Tuple[threading.Thread, ...] = ()
        self._stop = threading.Event()
        self._gen = 0
        self._pending: Optional[Tuple[Any, int]] = None
        self.latest: Optional[Any] = None
        self._error: Optional[BaseException] = None
        self._error_raised = False
        self._source_done = False
        self._running = False
        self._started = False

    # -- lifetime -------------------------------------------------------------------------------
    def start(self, join_timeout: float = 5.0) -> None:
        with self._life:
            with self.cond:
                if self._running:
                    raise EdgeqError("this ClosedLoop is already running; stop() it before start()")
            for t in self._threads:  # the previous run's threads: gone before a new run starts
                if t is not threading.current_thread():
                    t.join(join_timeout)
            if any(t.is_alive() and t.name.endswith("grabber") for t in self._threads):
                raise EdgeqError(
                    "the frame source has not returned from its read of the previous run after "
                    f"{join_timeout:g} s; start() will not run a second grabber on it (make the source's "
                    "read return, e.g. with a timeout)"
                )
            with self.cond:
                self._gen += 1
                gen = self._gen
                self._stop = threading.Event()
                self._pending, self.latest, self._error, self._error_raised = None, None, None, False
                self._source_done = False
                self.on_start()
                self._running = self._started = True
            stop = self._stop
            threads = [
                threading.Thread(target=self._work, args=(gen, stop), name="edgeq-loop-worker", daemon=True)
            ]
            if self.source is not None:
                threads.append(
                    threading.Thread(
                        target=self._grab, args=(gen, stop), name="edgeq-loop-grabber", daemon=True
                    )
                )
            self._threads = tuple(threads)
            for t in threads:
                t.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop and join the threads; a source blocked in its own read is left to finish in its
        daemon thread after ``timeout`` (its run is over: it can no longer touch this loop)."""
        with self._life:
            with self.cond:
                self._stop.set()
                self._running = False
                self.cond.notify_all()
            threads = self._threads
        for t in threads:
            if t is not threading.current_thread():
                t.join(timeout)

    @property
    def running(self) -> bool:
        return self._running and not self._stop.is_set() and any(t.is_alive() for t in self._threads)

    def _current(self, gen: int, stop: threading.Event) -> bool:
        return gen == self._gen and not stop.is_set()

    # -- input ----------------------------------------------------------------------------------
    def put(self, frame: Any, gen: Optional[int] = None) -> bool:
        """Fill the slot (replacing a frame not yet taken); False when ``gen``'s run is over."""
        with self.cond:
            if gen is not None and gen != self._gen:
                return False
            replaced = self._pending is not None
            self.stats.frame_arrived(self.clock(), replaced)
            self._pending = (frame, self.stats.frames)
            self.cond.notify_all()
            return True

    def _grab(self, gen: int, stop: threading.Event) -> None:
        src = self.source
        try:
            while self._current(gen, stop):
                try:
                    item = next(src) if hasattr(src, "__next__") else src()
                except StopIteration:
                    item = None
                if item is None:  # the source ended (an exhausted iterator, a callable's None)
                    break
                if not self._current(gen, stop):  # a read that returned after stop(): not this run's
                    return
                if not self.put(self.to_frame(item), gen):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the caller, never swallowed
            self.fail(e, gen)
        finally:
            with self.cond:
                if gen == self._gen:
                    self._source_done = True
                self.cond.notify_all()

    # -- the worker -----------------------------------------------------------------------------
    def _work(self, gen: int, stop: threading.Event) -> None:
        try:
            while True:
                with self.cond:
                    while self._pending is None and self._current(gen, stop) and not self._source_done:
                        self.cond.wait()
                    if not self._current(gen, stop) or self._pending is None:
                        return
                    frame, number = self._pending
                    self._pending = None
                self.decide(frame, number)
        except BaseException as e:  # noqa: BLE001 - handed to the caller, never swallowed
            self.fail(e, gen)
        finally:
            with self.cond:
                self.cond.notify_all()  # wake wait() callers: the loop ended

    def publish(self, decision: Any) -> None:
        """Make ``decision`` the newest (called by ``decide`` under :attr:`cond`)."""
        self.latest = decision
        self.cond.notify_all()

    # -- errors ---------------------------------------------------------------------------------
    def fail(self, e: BaseException, gen: Optional[int] = None) -> None:
        with self.cond:
            if gen is not None and gen != self._gen:
                return  # a thread of a finished run
            if self._error is None:
                self._error = e
            self._stop.set()
            self.cond.notify_all()

    def raise_error(self, once: bool = False) -> None:
        e = self._error
        if e is None or (once and self._error_raised):
            return
        self._error_raised = True
        raise e

    # -- output ---------------------------------------------------------------------------------
    def wait(self, timeout: Optional[float], after: Optional[int]) -> Optional[Any]:
        """Block until a decision newer than index ``after`` exists; see ``ClosedLoop.wait``."""
        if timeout is not None and not timeout >= 0:
            raise EdgeqError(f"wait timeout {timeout!r} is not accepted; expected seconds >= 0 or None")
        with self.cond:
            if not self._started:
                raise EdgeqError(
                    "this ClosedLoop was never started; start() it (or use 'with "
                    "ClosedLoop(...)') before wait()"
                )
            last = self.latest.index if self.latest is not None else -1
            want = last if after is None else after
            deadline = None if timeout is None else time.monotonic() + timeout
            while self._error is None and (self.latest is None or self.latest.index <= want):
                if not self._running or self._stop.is_set() or not self._worker_busy():
                    break  # stopped, or the worker ended (its source ran out): no newer decision comes
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                self.cond.wait(min(left, 0.1) if left is not None else 0.1)
        self.raise_error()
        d = self.latest
        return d if d is not None and d.index > want else None

    def _worker_busy(self) -> bool:
        return bool(self._threads) and self._threads[0].is_alive()

    def join(self, timeout: Optional[float] = None) -> bool:
        """Wait for the source to end and its last frame to be decided; True when it did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        threads: List[threading.Thread] = list(self._threads)
        for t in threads:
            if t is not threading.current_thread():
                t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        self.raise_error()
        return not any(t.is_alive() for t in threads)
