"""edgeq.ClosedLoop and its One Euro smoothing: newest-frame dropping, errors, stop/start, filters.

The filter is checked against the CHI 2012 paper's formulas worked by hand (numbers written out)
and against a literal transcription of the paper's pseudo-code; the loop's threading against a
fake runtime whose steps the test holds and releases; the grasp target against the argmax of the
full Q maps of the tiny fixture model.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any, List, Optional

import numpy as np
import pytest

from edgeq import ClosedLoop, EdgeqError, Runtime
from edgeq.runtime.action import Action
from edgeq.runtime.closed_loop import Frame
from edgeq.runtime.filters import AngleFilter, OneEuroFilter, OneEuroParams, Smoothing, wrap
from edgeq.runtime.sources import PacedSource, replay
from edgeq.runtime.spec import ModelSpec

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
#: Bound on each wait for an event (a step held or released, a decision, a thread's end): generous
#: for a machine 3x slower than a 2-core Zen 3 under load 4. Waits end at the event, not at it.
BOUND = 120.0


# -- One Euro filter ------------------------------------------------------------------------------
def paper_one_euro(xs: List[float], ts: List[float], fcmin: float, beta: float, dcut: float) -> List[float]:
    """The paper's pseudo-code, transcribed literally (scalar)."""

    def alpha(rate: float, cutoff: float) -> float:
        tau = 1.0 / (2 * math.pi * cutoff)
        te = 1.0 / rate
        return 1.0 / (1.0 + tau / te)

    out, xhat, dxhat = [], None, 0.0
    for i, x in enumerate(xs):
        if xhat is None:
            xhat = x
        else:
            rate = 1.0 / (ts[i] - ts[i - 1])
            dx = (x - xhat) * rate
            dxhat = alpha(rate, dcut) * dx + (1 - alpha(rate, dcut)) * dxhat
            cutoff = fcmin + beta * abs(dxhat)
            a = alpha(rate, cutoff)
            xhat = a * x + (1 - a) * xhat
        out.append(xhat)
    return out


def test_one_euro_step_matches_hand_worked_numbers() -> None:
    # Step 0 -> 1 at 50 Hz, fc_min 1 Hz, beta 0.5, d_cutoff 1 Hz. By hand, sample 1 (Te = 0.02):
    # alpha_d = 1/(1 + (1/2pi)/0.02) = 0.111635; dx = 50; dx_hat = 5.58176;
    # fc = 1 + 0.5 * 5.58176 = 3.79088 Hz; alpha = 1/(1 + (1/(2pi 3.79088))/0.02) = 0.322659.
    f = OneEuroFilter(OneEuroParams(min_cutoff=1.0, beta=0.5, d_cutoff=1.0))
    assert f(0.0, 0.0) == 0.0
    assert f(1.0, 0.02) == pytest.approx(0.322659, abs=1e-5)
    assert f.cutoff == pytest.approx(3.79088, abs=1e-4)
    # sample 2: dx = (1 - 0.322659)/0.02 = 33.8670; dx_hat = 0.111635*33.867 + 0.888365*5.58176 = 8.73956
    # fc = 5.36978; alpha = 1/(1 + 0.0296393/0.02) = 0.402909; x = 0.322659 + 0.402909*0.677341 = 0.595571
    assert f(1.0, 0.04) == pytest.approx(0.595571, abs=1e-5)


def test_one_euro_equals_paper_pseudocode_on_noisy_irregular_signal() -> None:
    rng = np.random.default_rng(0)
    ts = np.cumsum(rng.uniform(0.01, 0.05, size=200)).tolist()
    xs = (np.sin(np.asarray(ts)) + rng.normal(0, 0.05, size=200)).tolist()
    f = OneEuroFilter(OneEuroParams(1.5, 0.3, 1.2))
    ours = [f(x, t) for x, t in zip(xs, ts)]
    assert ours == pytest.approx(paper_one_euro(xs, ts, 1.5, 0.3, 1.2), abs=1e-12)


def test_jitter_is_smoothed_but_a_jump_passes_quickly() -> None:
    rng = np.random.default_rng(1)
    dt, n = 1 / 30, 300
    # a still object, 30 Hz: object-centre targets jitter by millimetres (2 mm here), and even a
    # 1 cm jitter (targets on the coarse grid) still loses 40 % of its spread with the defaults
    coarse = 0.5 + np.random.default_rng(2).normal(0.0, 0.01, size=n)
    f = OneEuroFilter(Smoothing().position)
    out = np.array([f(x, i * dt) for i, x in enumerate(coarse)])
    assert np.std(out[30:]) < 0.6 * np.std(coarse[30:])
    still = 0.5 + rng.normal(0.0, 0.002, size=n)
    f = OneEuroFilter(Smoothing().position)  # the defaults
    out = np.array([f(x, i * dt) for i, x in enumerate(still)])
    assert np.std(out[30:]) < 0.35 * np.std(still[30:])
    # then the target jumps 15 cm to another object: the speed term opens the filter
    jump = [f(0.65, (n + i) * dt) for i in range(10)]
    slow = OneEuroFilter(OneEuroParams(1.0, 0.0, 1.0))  # the same filter without the speed term
    for i, x in enumerate(still):
        slow(x, i * dt)
    last_slow = slow.value
    jump_slow = [slow(0.65, (n + i) * dt) for i in range(10)]
    covered = (np.array(jump) - out[-1]) / (0.65 - out[-1])
    covered_slow = (np.array(jump_slow) - last_slow) / (0.65 - last_slow)
    assert covered[4] > 0.85  # within 5 frames (0.17 s) most of the way
    assert covered_slow[4] < 0.65  # a plain 1 Hz low-pass: 1 - (1 - 0.173)^5 = 0.61
    assert np.all(covered > covered_slow)


def test_vector_filter_uses_the_speed_norm() -> None:
    fx = OneEuroFilter(OneEuroParams(1.0, 5.0, 1.0))
    fd = OneEuroFilter(OneEuroParams(1.0, 5.0, 1.0))
    fx([0.0, 0.0, 0.0], 0.0)
    fd([0.0, 0.0, 0.0], 0.0)
    d = 1 / math.sqrt(2)
    for i in range(1, 6):
        a, b = fx([0.1, 0.0, 0.0], i * 0.02), fd([0.1 * d, 0.1 * d, 0.0], i * 0.02)
        assert np.hypot(*a[:2]) == pytest.approx(np.hypot(*b[:2]), rel=1e-12)


def test_a_stale_or_repeated_timestamp_leaves_the_state() -> None:
    f = OneEuroFilter()
    f(1.0, 1.0)
    assert f(5.0, 1.0) == 1.0 and f(5.0, 0.5) == 1.0


def test_angle_filter_wraps_modulo_180_without_flips() -> None:
    f = AngleFilter(OneEuroParams(1.0, 0.02, 1.0), period=180.0)
    raw = [175.0, 5.0, 178.0, 2.0, 179.0, 1.0] * 10  # jitter around the 0 / 180 seam
    out = [f(a, i / 30) for i, a in enumerate(raw)]
    assert all(abs(wrap(a, 180.0)) < 6.0 for a in out)  # stays near 0 == 180, never near 90
    g = AngleFilter(OneEuroParams(1.0, 0.02, 1.0))
    flips = [g(a, i / 30) for i, a in enumerate([10.0, 190.0, 10.0, 370.0, -170.0])]  # one grasp
    assert flips == pytest.approx([10.0] * 5)
    h = AngleFilter(OneEuroParams(5.0, 0.0, 1.0))
    turning = [(170.0 + 2.0 * i) % 360.0 for i in range(30)]  # crosses 180 (and 360) smoothly
    sm = [h(a, i / 30) for i, a in enumerate(turning)]
    steps = [abs(wrap(b - a, 180.0)) for a, b in zip(sm, sm[1:])]
    assert max(steps) < 2.5 and all(0.0 <= a < 180.0 for a in sm)


def test_smoothing_layers_and_bad_values() -> None:
    s = Smoothing.resolve({"position": {"beta": 3.0}}, {"angle": {"min_cutoff": 2.0}, "angle_period": 360})
    assert s.position.beta == 3.0 and s.position.min_cutoff == 1.0
    assert s.angle.min_cutoff == 2.0 and s.angle_period == 360.0
    with pytest.raises(EdgeqError, match="min_cutoff"):
        OneEuroParams(min_cutoff=0.0)
    with pytest.raises(EdgeqError, match="unknown One Euro"):
        Smoothing.resolve({"position": {"cutoff": 1.0}})
    with pytest.raises(EdgeqError, match="unknown smoothing"):
        Smoothing.resolve({"pos": {}})


# -- the loop's threads (a fake runtime the test holds and releases) ------------------------------
class FakeRuntime:
    """Steps on heightmaps whose depth[0, 0] names the frame; can be held by the test."""

    def __init__(self, delay: float = 0.0, fail_at: Optional[int] = None, extra: Any = None) -> None:
        self.spec = ModelSpec(extra=extra or {})
        self.delay, self.fail_at = delay, fail_at
        self.seen: List[int] = []
        self.gate: Optional[threading.Event] = None
        self.entered = threading.Event()
        self.stats: dict = {}

    def step(self, color: np.ndarray, depth: np.ndarray, previous: Any = None) -> Action:
        assert previous is None  # the loop switches the no-repeat rule off
        n = int(depth[0, 0])
        self.entered.set()
        if self.gate is not None:
            self.gate.wait(BOUND)
        if self.delay:
            time.sleep(self.delay)
        if self.fail_at is not None and len(self.seen) + 1 >= self.fail_at:
            raise EdgeqError(f"backend broke on frame {n}")
        self.seen.append(n)
        return Action("grasp", 0, 0.0, (0, 0), 1.0, (0.01 * n, 0.0, 0.0))


def frame(n: int, stamp: Optional[float] = None) -> Frame:
    depth = np.full((4, 4), float(n), dtype=np.float32)
    return Frame(np.zeros((4, 4, 3), np.uint8), depth, time.perf_counter() if stamp is None else stamp)


def test_frames_arriving_while_it_works_are_dropped_and_the_newest_is_decided() -> None:
    rt = FakeRuntime()
    rt.gate = threading.Event()
    with ClosedLoop(rt) as loop:
        loop.submit(frame(1))
        assert rt.entered.wait(BOUND)
        for n in range(2, 7):  # the worker is held on frame 1: 2..5 are replaced, 6 waits
            loop.submit(frame(n))
        assert loop.latest() is None  # never blocks while a step runs:
        assert rt.seen == []  # it returned while frame 1's step was still held
        rt.gate.set()
        d = loop.wait(timeout=BOUND, after=0)
        assert d is not None and d.frame_number == 6
        stats = loop.stats_dict()
    assert rt.seen == [1, 6]
    assert (stats["frames"], stats["decisions"], stats["dropped"]) == (6, 2, 4)


def test_iterator_source_counts_every_frame() -> None:
    rt = FakeRuntime(delay=0.01)
    frames = iter([frame(n) for n in range(1, 41)])
    loop = ClosedLoop(rt, frames).start()
    assert loop.join(timeout=BOUND)
    s = loop.stats_dict()
    loop.stop()
    assert s["frames"] == 40 and s["decisions"] + s["dropped"] == 40
    assert rt.seen == sorted(rt.seen) and rt.seen[-1] == 40  # newest first, the last one decided
    assert loop.latest().raw.position[0] == pytest.approx(0.40)


def test_worker_error_surfaces_in_the_caller() -> None:
    rt = FakeRuntime(fail_at=3)
    loop = ClosedLoop(rt).start()
    for n in range(1, 3):  # each frame decided before the next comes, so none is dropped
        loop.submit(frame(n))
        assert loop.wait(timeout=BOUND, after=n - 2) is not None
    loop.submit(frame(3))
    with pytest.raises(EdgeqError, match="backend broke on frame 3"):
        loop.wait(timeout=BOUND)
    assert not loop.running
    with pytest.raises(EdgeqError, match="backend broke"):  # sticky: every read says so
        loop.latest()
    loop.stop()  # already reported: stop does not raise it again


def test_unread_error_is_raised_by_stop_and_source_and_callback_errors_surface() -> None:
    loop = ClosedLoop(FakeRuntime(fail_at=1)).start()
    loop.submit(frame(1))
    end = time.monotonic() + BOUND
    while loop.running and time.monotonic() < end:  # the worker fails on frame 1 and ends the run
        time.sleep(0.01)
    assert not loop.running
    with pytest.raises(EdgeqError, match="backend broke"):
        loop.stop()

    def broken_source() -> Any:
        raise OSError("camera unplugged")

    loop = ClosedLoop(FakeRuntime(), broken_source).start()
    with pytest.raises(OSError, match="camera unplugged"):
        loop.join(timeout=BOUND)
    loop.stop()

    def bad_callback(d: Any) -> None:
        raise RuntimeError("controller refused the target")

    loop = ClosedLoop(FakeRuntime(), iter([frame(1)]), callback=bad_callback).start()
    with pytest.raises(RuntimeError, match="controller refused"):
        loop.join(timeout=BOUND)
    loop.stop()


def test_stop_and_start_again() -> None:
    rt = FakeRuntime()
    loop = ClosedLoop(rt)
    loop.start()
    with pytest.raises(EdgeqError, match="already running"):
        loop.start()
    loop.submit(frame(1))
    assert loop.wait(timeout=BOUND, after=-1) is not None
    loop.stop()
    assert not loop.running
    loop.start()  # a new run: counts, filter and last target start again
    assert loop.latest() is None and loop.stats_dict()["frames"] == 0
    loop.submit(frame(7))
    d = loop.wait(timeout=BOUND, after=-1)
    loop.stop()
    assert d is not None and d.index == 0 and d.smoothed.position[0] == pytest.approx(0.07)
    with pytest.raises(EdgeqError, match="submit"):
        ClosedLoop(rt, iter([])).submit(frame(1))
    with pytest.raises(EdgeqError, match="track"):
        ClosedLoop(rt, track="push")


class BlockingSource:
    """A camera whose read blocks until the test releases it; counts readers inside a read."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.inside = 0
        self.most_inside = 0
        self.reads = 0
        self.lock = threading.Lock()
        self.n = 0

    def __call__(self) -> Any:
        with self.lock:
            self.inside += 1
            self.reads += 1
            self.most_inside = max(self.most_inside, self.inside)
        try:
            self.release.wait(BOUND)
            self.n += 1
            return frame(100 + self.n)
        finally:
            with self.lock:
                self.inside -= 1


def test_stop_then_start_never_runs_two_grabbers_on_one_source() -> None:
    src = BlockingSource()
    loop = ClosedLoop(FakeRuntime(), src).start()
    deadline = time.monotonic() + BOUND
    while src.inside == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert src.inside == 1
    loop.stop(timeout=0.05)  # the grabber is still blocked in the camera's read (until release)
    t0 = time.monotonic()
    with pytest.raises(EdgeqError, match="second grabber") as info:
        loop.start(timeout=0.2)
    assert time.monotonic() - t0 < BOUND / 4 and "\n" not in str(
        info.value
    )  # gave up, did not wait for the read
    assert src.most_inside == 1 and not loop.running
    src.release.set()  # the old read returns: its frame belongs to the finished run
    loop.start(timeout=BOUND)
    d = loop.wait(timeout=BOUND, after=-1)
    loop.stop()
    assert src.most_inside == 1, "two grabbers read the source at once"
    assert d is not None and d.frame_number >= 1 and loop.stats.frames >= 1
    # the frame the old grabber read after stop() was not counted in the new run's figures
    assert loop.stats.frames <= src.reads - 1


def test_wait_before_start_raises_and_after_stop_returns() -> None:
    loop = ClosedLoop(FakeRuntime())
    done: List[Any] = []

    def call() -> None:
        try:
            done.append(loop.wait())  # no timeout: must still come back
        except EdgeqError as e:
            done.append(e)

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(BOUND)
    assert not t.is_alive(), "wait() before start() hung"
    assert isinstance(done[0], EdgeqError) and "start()" in str(done[0])
    loop.start()
    loop.stop()
    t = threading.Thread(target=call, daemon=True)  # after stop: no timeout, and it still comes back
    t.start()
    t.join(BOUND)
    assert not t.is_alive(), "wait() after stop() hung"
    assert done[1] is None
    with pytest.raises(EdgeqError, match="timeout"):
        ClosedLoop(FakeRuntime()).start().wait(timeout=float("nan"))


K_CAM = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


@pytest.mark.parametrize(
    "intrinsics, pose, words",
    [
        ([[math.nan, 0, 32], [0, 500, 24], [0, 0, 1]], np.eye(4), "intrinsics"),
        (np.zeros((3, 3)), np.eye(4), "fx, fy > 0"),
        (K_CAM, np.full((4, 4), math.nan), "camera_pose"),
        (K_CAM, np.diag([2.0, 2.0, 2.0, 1.0]), "rigid"),
        (K_CAM, None, "both intrinsics"),
        (None, np.eye(4), "both intrinsics"),
    ],
)
def test_camera_frames_with_bad_intrinsics_or_poses_are_refused(
    intrinsics: Any, pose: Any, words: str
) -> None:
    color, depth = np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 0.5, np.float32)
    loop = ClosedLoop(FakeRuntime()).start()
    try:
        with pytest.raises(EdgeqError) as info:  # refused in the caller, as step_camera refuses it
            loop.submit(color, depth, intrinsics=intrinsics, pose=pose)
        assert words in str(info.value) and "\n" not in str(info.value)
        assert loop.running and loop.stats.frames == 0  # the loop goes on
    finally:
        loop.stop()
    # a Frame is checked when it is made: a source cannot hand the worker such a frame either
    with pytest.raises(EdgeqError) as made:
        Frame(color, depth, 1.0, None if intrinsics is None else np.asarray(intrinsics, float), pose)
    assert words in str(made.value)


@pytest.mark.parametrize("stamp", [math.nan, math.inf, -math.inf, 1e300, "soon"])
def test_non_finite_stamps_are_refused_and_never_freeze_the_target(stamp: Any) -> None:
    loop = ClosedLoop(FakeRuntime()).start()
    try:
        loop.submit(frame(1, stamp=1.0))
        assert loop.wait(timeout=BOUND, after=-1) is not None
        with pytest.raises(EdgeqError, match="frame stamp"):
            loop.submit(np.zeros((4, 4, 3), np.uint8), np.full((4, 4), 2.0, np.float32), stamp)
        loop.submit(frame(5, stamp=1.1))  # the next good frame still moves the smoothed target
        d = loop.wait(timeout=BOUND, after=0)
        assert d is not None and d.smoothed.position[0] > 0.01
    finally:
        loop.stop()
    # a source giving such a stamp stops the loop with the same one line
    src = iter([(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), stamp)])
    with pytest.raises(EdgeqError, match="frame stamp"):
        with ClosedLoop(FakeRuntime(), src) as loop2:
            loop2.join(timeout=BOUND)
    f = OneEuroFilter()
    f(1.0, 0.0)
    with pytest.raises(EdgeqError, match="sample time"):
        f(2.0, math.nan)
    with pytest.raises(EdgeqError, match="finite"):
        f(math.nan, 1.0)
    assert f(2.0, 1.0) != 1.0  # the state was not poisoned


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: OneEuroParams(min_cutoff=math.inf), "min_cutoff inf"),
        (lambda: OneEuroParams(min_cutoff=math.nan), "min_cutoff nan"),
        (lambda: OneEuroParams(beta=math.nan), "beta nan"),
        (lambda: OneEuroParams(beta=math.inf), "beta inf"),
        (lambda: OneEuroParams(d_cutoff=1e9), "d_cutoff 1000000000.0"),
        (lambda: AngleFilter(period=math.inf), "angle period inf"),
        (lambda: AngleFilter(period=math.nan), "angle period nan"),
        (lambda: Smoothing.resolve({"angle_period": math.inf}), "angle_period inf"),
        (lambda: ClosedLoop(FakeRuntime(), smoothing={"position": {"beta": math.nan}}), "beta nan"),
        (lambda: ClosedLoop(FakeRuntime(), stats_window=10**9), "stats_window 1000000000"),
        (lambda: ClosedLoop(FakeRuntime(), stats_window=0), "stats_window 0"),
        (lambda: ClosedLoop(FakeRuntime(), stats_window=2.5), "stats_window 2.5"),
    ],
)
def test_smoothing_and_window_bounds(make: Any, words: str) -> None:
    with pytest.raises(EdgeqError) as info:
        make()
    assert words in str(info.value) and "not accepted" in str(info.value) and "\n" not in str(info.value)


def test_spec_smoothing_is_used_and_the_call_overrides_it() -> None:
    rt = FakeRuntime(extra={"closed_loop": {"smoothing": {"position": {"beta": 7.0}, "angle_period": 360}}})
    assert ClosedLoop(rt).smoothing.position.beta == 7.0
    loop = ClosedLoop(rt, smoothing={"position": {"beta": 2.0}})
    assert loop.smoothing.position.beta == 2.0 and loop.smoothing.angle_period == 360.0


def test_figures_from_a_paced_camera() -> None:
    """The figures' bounds follow from the step's 30 ms sleep alone (it sleeps at least that
    long), so they hold at any machine speed: no more than 1/30 ms decisions per second of wall
    or worker time, each target at least 30 ms older than its frame, every frame decided or
    dropped, every tick delivered or skipped."""
    rt = FakeRuntime(delay=0.03)  # a 30 ms step against a 100 Hz camera: about 2 of 3 frames dropped
    loop = ClosedLoop(
        rt, replay([(np.zeros((4, 4, 3), np.uint8), np.full((4, 4), 1.0, np.float32))], 100.0, limit=60)
    )
    with loop:
        assert loop.join(timeout=BOUND)
    s = loop.stats_dict()
    # a tick the grabber was late for (a loaded machine) is skipped, as a camera skips it
    assert s["frames"] + loop.source.skipped == 60 and s["decisions"] + s["dropped"] == s["frames"]
    assert s["decisions"] >= 1 and s["decisions"] == len(rt.seen)
    assert s.get("decisions_per_s", 0.0) <= 1 / 0.03 + 1e-6 and 0.0 < s["capacity_hz"] <= 1 / 0.03 + 1e-6
    assert s["frame_age_ms"]["p50"] >= 30.0
    assert "frame age" in loop.stats_text() and "dropped" in loop.stats_text()


def test_paced_source_stamps_ticks_and_skips_late_ones() -> None:
    src = PacedSource(lambda i, t: (i, t), hz=50.0)
    i0, t0 = src()
    i1, t1 = src()
    assert (i0, i1) == (0, 1) and t1 - t0 == pytest.approx(0.02)
    time.sleep(0.11)  # the reader is late by more than 5 ticks
    i2, t2 = src()
    assert i2 >= 6 and src.skipped == i2 - 2 and t2 == pytest.approx(t0 + i2 / 50.0)
    with pytest.raises(EdgeqError, match="camera rate"):
        PacedSource(lambda i, t: None, hz=0)


# -- a real model: the grasp target and camera frames ---------------------------------------------
@pytest.fixture(scope="module")
def tiny_rt() -> Runtime:
    rt = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32")
    yield rt
    rt.close()


def test_grasp_target_is_the_best_grasp_of_the_full_q_maps(tiny_rt: Runtime) -> None:
    data = np.load(FIXTURES / "scenes.npz")
    scenes = list(zip(data["color"], data["depth"]))
    with ClosedLoop(tiny_rt, track="grasp") as loop:
        for color, depth in scenes:
            loop.submit(color, depth)
            d = loop.wait(timeout=BOUND)
            q = tiny_rt.last_q  # (2, K, H, W): the grasp channel's argmax, computed independently
            k, r, c = np.unravel_index(int(np.argmax(q[1])), q[1].shape)
            assert d.raw.primitive == "grasp"
            res, (x0, _), (y0, _) = tiny_rt.spec.resolution, *tiny_rt.spec.workspace[:2]
            # the target is that cell's grasp position (edgeq.runtime.target: the object's centre
            # under it, within one coarse cell of the cell centre, or the cell centre itself)
            want = tiny_rt.postprocessor.action(
                (1, int(k), int(r), int(c)), float(q[1, k, r, c]), depth
            ).position
            assert d.raw.position == pytest.approx(want, abs=1e-9)
            spacing = tiny_rt.spec.pad_size / tiny_rt.spec.output_size * res
            assert abs(d.raw.position[0] - ((c + 0.5) * res + x0)) <= spacing + 1e-9
            assert abs(d.raw.position[1] - ((r + 0.5) * res + y0)) <= spacing + 1e-9
            assert d.raw.angle_deg == pytest.approx((k * 22.5) % 180.0)
            assert d.raw.q == pytest.approx(float(q[1, k, r, c]), rel=1e-4)


def test_camera_frame_gives_the_step_camera_action(tiny_rt: Runtime) -> None:
    rng = np.random.default_rng(0)
    depth = (0.5 + rng.uniform(-0.05, 0.0, size=(60, 80))).astype(np.float32)  # camera 0.5 m above
    color = rng.integers(0, 255, size=(60, 80, 3), dtype=np.uint8)
    k = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
    pose[:3, 3] = (-0.5, 0.0, 0.5)
    expected = tiny_rt.step_camera(color, depth, k, pose, previous=None)
    with ClosedLoop(tiny_rt, track="best") as loop:
        loop.submit(Frame(color, depth, time.perf_counter(), intrinsics=k, pose=pose))
        d = loop.wait(timeout=BOUND)
    assert d.action.key() == expected.key()
    assert d.raw.position == pytest.approx(expected.position)
