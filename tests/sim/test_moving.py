"""The moving block of ``edgeq loop --sim``: paths, the rendered block where the path says, scoring."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from edgeq import EdgeqError, Runtime
from edgeq.runtime.action import Action
from edgeq.runtime.closed_loop import Decision, Target
from edgeq.sim.moving import BlockPath, MovingBlock, SceneConfig, grasp_axis, make_camera
from edgeq.sim.tracking import score, track, write_png

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_line_goes_out_and_back_at_the_set_speed() -> None:
    p = BlockPath("line", speed=0.05, centre=(-0.5, 0.0), size=0.08, yaw_deg=30.0)
    assert p.pose(0.0)[:2] == pytest.approx((-0.58, 0.0))
    assert p.pose(0.16 / 0.05)[:2] == pytest.approx((-0.42, 0.0))  # the far end after 16 cm
    assert p.pose(0.32 / 0.05)[:2] == pytest.approx((-0.58, 0.0))  # and back
    assert p.pose(1.0)[0] - p.pose(0.9)[0] == pytest.approx(0.005)
    assert p.pose(1.0)[2] == pytest.approx(math.radians(30.0))


def test_circle_keeps_its_radius_and_turns_the_block_along_the_motion() -> None:
    p = BlockPath("circle", speed=0.05, size=0.08)
    for t in (0.0, 1.3, 7.7):
        x, y, yaw = p.pose(t)
        assert math.hypot(x + 0.5, y) == pytest.approx(0.08)
        dx, dy = np.subtract(p.pose(t + 1e-4)[:2], (x, y)) / 1e-4
        assert math.hypot(dx, dy) == pytest.approx(0.05, rel=1e-3)
        assert math.atan2(dy, dx) == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)), abs=1e-3)


def test_hand_path_is_smooth_pauses_and_stays_in_its_area() -> None:
    p = BlockPath("hand", speed=0.05, size=0.08, seed=3)
    ts = np.arange(0.0, 60.0, 0.005)
    xy = np.array([p.pose(t)[:2] for t in ts])
    v = np.hypot(*np.diff(xy, axis=0).T) / 0.005
    assert v.max() < 0.05 * 1.875 * 1.01  # minimum jerk peaks at 1.875 x the mean speed
    assert (v < 1e-9).mean() > 0.1  # it rests at each point
    assert np.hypot(xy[:, 0] + 0.5, xy[:, 1]).max() <= 0.08 + 1e-9
    assert p.pose(10.0) == BlockPath("hand", speed=0.05, size=0.08, seed=3).pose(10.0)  # seeded


def test_bad_path_values() -> None:
    with pytest.raises(EdgeqError, match="did you mean 'circle'"):
        BlockPath("circel")
    with pytest.raises(EdgeqError, match="speed"):
        BlockPath("line", speed=0.0)


def test_grasp_axis_is_across_the_narrow_side() -> None:
    assert grasp_axis("long_box", 0.0) == (90.0, 180.0)  # 5 x 2.5 cm: jaws close along y
    assert grasp_axis("long_box", math.radians(120.0)) == pytest.approx((30.0, 180.0))
    assert grasp_axis("cube", math.radians(100.0)) == pytest.approx((10.0, 90.0))


def test_rendered_block_sits_where_the_path_says() -> None:
    path = BlockPath("circle", speed=0.05, size=0.08)
    scene = MovingBlock(path, "long_box")
    try:
        for t in (0.0, 2.0, 4.5):
            _, depth, (x, y, yaw) = scene.render(t)
            rows, cols = np.nonzero(depth > 0.01)
            cx, cy = (cols.mean() + 0.5) * 0.002 - 0.724, (rows.mean() + 0.5) * 0.002 - 0.224
            assert (cx, cy) == pytest.approx((x, y), abs=0.002)
            assert depth.max() == pytest.approx(0.025, abs=0.002)  # a 2.5 cm tall box, nothing else
            assert rows.size * 0.002**2 == pytest.approx(0.05 * 0.025, rel=0.1)
    finally:
        scene.close()


def _decision(i: int, t: float, pos: tuple, angle: float, raw_angle: float) -> Decision:
    tgt = Target((pos[0], pos[1], 0.0), angle, "grasp", 1.0, t)
    raw = Target((pos[0], pos[1], 0.0), raw_angle % 180.0, "grasp", 1.0, t)
    act = Action("grasp", 0, raw_angle, (0, 0), 1.0, (pos[0], pos[1], 0.0))
    return Decision(i, raw, tgt, act, t, t, t, i + 1)


def test_score_measures_distance_and_angle_modulo_180() -> None:
    path = BlockPath("line", speed=0.05, yaw_deg=0.0)  # block axis for a grasp: 90 deg
    decisions = []
    for i in range(40):
        t = 2.0 + i * 0.05
        bx, by, _ = path.pose(t)
        ang = 89.0 if i % 2 else 91.0
        raw = 271.0 if i % 2 else 91.0  # the raw target flips by 180 deg each decision
        decisions.append(_decision(i, t, (bx + 0.01, by), ang, raw))
    r = score(decisions, SceneConfig(path), t0=0.0, settle_s=0.0)
    assert r["position_error_cm"]["median"] == pytest.approx(1.0)
    assert r["angle_error_deg"]["max"] == pytest.approx(1.0)
    assert r["raw_180_flips"] == 39
    assert r["smoothed_max_angle_step_deg"] == pytest.approx(2.0)


def test_thread_camera_tracking_runs_end_to_end(tmp_path: Path) -> None:
    rt = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32")
    try:
        r = track(
            rt,
            SceneConfig(BlockPath("line", speed=0.05)),
            hz=20.0,
            seconds=1.5,
            render="thread",
            settle_s=0.2,
        )
    finally:
        rt.close()
    assert r["loop"]["decisions"] >= 3 and r["loop"]["frames"] >= r["loop"]["decisions"]
    assert r["decisions_scored"] >= 1 and "median" in r["position_error_cm"]
    assert r["loop"]["frames"] == r["loop"]["decisions"] + r["loop"]["dropped"] or r["loop"]["frames"] == (
        r["loop"]["decisions"] + r["loop"]["dropped"] + 1
    )  # one frame may still wait at stop
    png = write_png(r, tmp_path / "track.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_process_camera_sends_frames_stamped_at_capture() -> None:
    cam = make_camera(SceneConfig(BlockPath("line", speed=0.05)), 30.0, render="process")
    t0 = time.perf_counter()
    cam.start(t0)
    try:
        frames = [cam() for _ in range(10)]
    finally:
        cam.close()
    stamps = [f.stamp for f in frames]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert all(f.meta["t"] == pytest.approx(f.stamp - t0) for f in frames)
    x, y, _ = frames[-1].meta["pose"]
    rows, cols = np.nonzero(frames[-1].depth > 0.01)
    assert ((cols.mean() + 0.5) * 0.002 - 0.724) == pytest.approx(x, abs=0.002)
