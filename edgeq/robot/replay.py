"""Camera frames (a bag, a RealSense) through :class:`edgeq.ClosedLoop`, with what it saw and decided.

Each :class:`~edgeq.robot.bag.CameraFrame` goes into the loop as a camera frame (intrinsics and
pose): the worker builds its heightmap as ``Runtime.step_camera`` does and decides. Two paces:

- ``rate=None``, as fast as possible: every frame is decided (the next frame is decoded while the
  worker decides the current one, and handed over when it is done), so the decisions are those of
  ``Runtime.step_camera`` frame by frame;
- ``rate=r``: frames are handed over at their recorded spacing divided by ``r`` (1: real time);
  a frame that arrives while the worker is busy replaces the one waiting (the loop's latest-frame
  rule), and is counted as dropped.

The report: every decision (the input stamp, action, Q, mode), the loop's figures (rate, latency
from hand-over to decision, dropped frames), the frames the source skipped and why, and the
wall time per frame against the decision step's own time (the replay's overhead). ``sink``
(:class:`~edgeq.robot.record.Recorder` or anything with ``write(record)``) gets each decision
with its heightmap and best Q maps; it is written from the caller's thread.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, List, Optional

import numpy as np

from ..errors import EdgeqError
from ..runtime.closed_loop import ClosedLoop, Decision, Frame

WAIT_S = 120.0  # bound on one decision (a first ONNX Runtime / OpenVINO call included)


class _Seen:
    """The runtime, as the loop sees it, keeping the last heightmap it was given (for the sink)."""

    def __init__(self, runtime: Any) -> None:
        self._rt = runtime
        self.heightmap: Any = None

    def step(self, color: np.ndarray, depth: np.ndarray, previous: Any = None) -> Any:
        self.heightmap = (color, depth)
        return self._rt.step(color, depth, previous)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rt, name)


def decision_mode(runtime: Any, action: Any) -> str:
    """What decided: the refine mode (``int8``, ``cells``, ``twin``...) and ``+rescored`` when the
    float twin re-scored this step's rotations."""
    refiner = getattr(runtime, "refiner", None)
    kind = getattr(getattr(refiner, "mode", None), "kind", None) or "plain"
    return f"{kind}+rescored" if getattr(action, "rescored", ()) else str(kind)


def best_maps(coarse: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """``(2, o, o)``: per primitive, the best Q over rotations of the coarse maps (heightmap frame)."""
    return None if coarse is None else np.asarray(coarse, dtype=np.float32).max(axis=1)


@dataclass(frozen=True)
class ReplayOptions:
    """How frames are replayed: at ``rate`` (None: as fast as possible; r: the recorded spacing
    divided by r), the loop's ``track`` target and ``smoothing`` options, at most ``limit`` frames
    (None: all of them)."""

    rate: Optional[float] = None
    track: str = "best"
    smoothing: Any = None
    limit: Optional[int] = None

    def __post_init__(self) -> None:
        rate = self.rate
        if rate is not None and not (isinstance(rate, (int, float)) and 0 < rate <= 1000):
            raise EdgeqError(
                f"rate {rate!r} is not accepted; expected a speed-up in (0, 1000] "
                "or None (as fast as possible)"
            )


def run(
    runtime: Any,
    frames: Iterable[Any],
    options: Optional[ReplayOptions] = None,
    sink: Any = None,
    progress: Optional[Callable[[int], None]] = None,
) -> Dict[str, Any]:
    """Replay ``frames`` through a :class:`ClosedLoop` on ``runtime`` as ``options`` say (None: the
    defaults); returns the report (module doc)."""
    options = options or ReplayOptions()
    rate, limit = options.rate, options.limit
    seen = _Seen(runtime)
    out: queue.Queue[Dict[str, Any]] = queue.Queue()

    def on_decision(d: Decision) -> None:  # worker thread, before its next step
        hm = seen.heightmap
        out.put(
            {
                "decision": d,
                "heightmap": hm,
                "q": best_maps(runtime.last_coarse),
                "mode": decision_mode(runtime, d.action),
            }
        )

    loop = ClosedLoop(seen, track=options.track, smoothing=options.smoothing, callback=on_decision)
    decisions: List[Dict[str, Any]] = []
    submitted = 0
    runtime.reset_stats()
    begin = time.perf_counter()
    t0 = first = None

    def drain(block_for: Optional[int]) -> None:
        while True:
            try:
                item = (
                    out.get(timeout=WAIT_S)
                    if block_for is not None and len(decisions) < block_for
                    else out.get_nowait()
                )
            except queue.Empty:
                if block_for is not None and len(decisions) < block_for:
                    loop.latest()  # raises the worker's error, if any
                    raise EdgeqError(f"no decision within {WAIT_S:g} s") from None
                return
            d = item["decision"]
            rec = _record(d, item["mode"])
            decisions.append(rec)
            if sink is not None:
                sink.write(dict(rec, heightmap=item["heightmap"], q_maps=item["q"], action=d.action))
            if progress is not None:
                progress(len(decisions))

    with loop:
        for frame in frames:
            if limit is not None and submitted >= limit:
                break
            if rate is None:
                drain(block_for=submitted)  # the previous frame is decided: hand over the next
            else:
                if first is None:
                    t0, first = time.perf_counter(), frame.stamp_ns
                due = t0 + (frame.stamp_ns - first) / 1e9 / rate
                pause = due - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
                drain(block_for=None)
            meta = {"index": frame.index, "stamp_ns": frame.stamp_ns}
            loop.submit(Frame(frame.color, frame.depth, loop.clock(), frame.intrinsics, frame.pose, meta))
            submitted += 1
        if rate is None:
            drain(block_for=submitted)
        else:
            _settle(loop)
            drain(block_for=None)
        wall = time.perf_counter() - begin
        stats = loop.stats_dict()
    return _report(runtime, decisions, stats, submitted, wall, rate)


def _settle(loop: ClosedLoop) -> None:
    """Wait until the frame left in the slot (if any) is decided: the loop's frame count settles."""
    deadline = time.perf_counter() + WAIT_S
    while time.perf_counter() < deadline:
        s = loop.stats_dict()
        if s["decisions"] + s["dropped"] >= s["frames"]:
            return
        loop.wait(timeout=0.5)
    loop.latest()


def _record(d: Decision, mode: str) -> Dict[str, Any]:
    a = d.action
    return {
        "stamp_ns": d.meta["stamp_ns"],
        "frame": d.meta["index"],
        "key": list(a.key()),
        **a.to_dict(),
        "mode": mode,
        "age_ms": (d.ready - d.stamp) * 1000.0,
    }


def _report(
    runtime: Any,
    decisions: List[Dict[str, Any]],
    stats: Dict[str, Any],
    submitted: int,
    wall: float,
    rate: Any,
) -> Dict[str, Any]:
    """The replay's figures. ``work_ms`` is the worker's time per decision (heightmap, network step,
    target: what ``step_camera`` costs); the overhead is the wall time per decision beyond it."""
    ages = [r["age_ms"] for r in decisions]
    report: Dict[str, Any] = {
        "decisions": decisions,
        "frames_given": submitted,
        "decided": len(decisions),
        "dropped_by_loop": stats.get("dropped", 0),
        "rate": "as fast as possible" if rate is None else f"{rate:g}x recorded",
        "wall_s": wall,
        "decisions_per_s": len(decisions) / wall if wall > 0 else None,
        "latency_ms": {
            "p50": float(np.percentile(ages, 50)) if ages else None,
            "p90": float(np.percentile(ages, 90)) if ages else None,
            "max": float(max(ages)) if ages else None,
        },
        "loop": stats,
    }
    work = (stats.get("work_ms") or {}).get("mean")
    total = ((stats.get("stages") or {}).get("total") or {}).get("mean_ms")
    if decisions and rate is None and work:
        per = wall / len(decisions) * 1000.0
        report.update(wall_per_decision_ms=per, decision_step_ms=work, network_step_ms=total)
        report["overhead_fraction"] = per / work - 1.0
    return report


def summary(report: Dict[str, Any]) -> str:
    """A few lines of a replay report: what was decided, how fast, what was skipped, what was written."""
    from ..runtime.loop_stats import format_summary

    lat = report["latency_ms"]
    lines = [
        f"{report['decided']} decisions on {report['frames_given']} frames ({report['rate']}), "
        f"{report['dropped_by_loop']} dropped by the loop; latency p50 {lat['p50'] or 0:.1f} ms, "
        f"max {lat['max'] or 0:.1f} ms",
    ]
    if "overhead_fraction" in report:
        lines.append(
            f"wall {report['wall_per_decision_ms']:.1f} ms per decision, decision step "
            f"{report['decision_step_ms']:.1f} ms (network {report['network_step_ms'] or 0:.1f} ms): "
            f"replay overhead {100 * report['overhead_fraction']:+.1f} %"
        )
    skipped = {k: v for k, v in (report.get("skipped") or {}).items() if v}
    lines.append("skipped: " + (", ".join(f"{k} {v}" for k, v in skipped.items()) or "none"))
    for key in ("recording", "decisions_bag"):
        if key in report:
            lines.append(f"wrote {report[key]}")
    lines.append(format_summary(report["loop"]))
    return "\n".join(lines)
