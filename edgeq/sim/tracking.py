"""How well a closed loop follows a moving block: ``edgeq loop --sim`` (see ``moving.py``).

:func:`track` runs an :class:`edgeq.ClosedLoop` on a :class:`~edgeq.sim.moving.MovingBlock`
camera for some seconds and scores every decision against where the block truly was when the
target became ready (what a controller following the target lags by): the distance in the table
plane from the smoothed target to the block's centre, and the angle between the target's jaw
axis and the axis across the block's narrow side, modulo the grasp symmetry (180 deg; 90 for a
cube). The same errors for the raw targets, the error against the block at capture time (the
policy's own offset, without the loop's lag), and jumps: raw targets flipping by 180 deg between
consecutive decisions (the filter must absorb them) and the largest smoothed step.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Union

import numpy as np

from ..fileio import save_figure
from ..runtime.closed_loop import ClosedLoop, Decision
from ..runtime.filters import Smoothing, wrap
from .moving import SceneConfig, grasp_axis, make_camera


def _pct(a: np.ndarray) -> Dict[str, float]:
    if a.size == 0:
        return {}
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {
        "median": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def track(
    runtime: Any,
    config: SceneConfig,
    hz: float = 30.0,
    seconds: float = 20.0,
    render: str = "process",
    smoothing: Union[Smoothing, Mapping[str, Any], None] = None,
    track_mode: str = "grasp",
    settle_s: float = 1.0,
    progress: Optional[Callable[[float], None]] = None,
) -> Dict[str, Any]:
    """Run the loop for ``seconds`` on the moving block; the report (figures, errors, series)."""
    camera = make_camera(config, hz, render)
    decisions: List[Decision] = []
    load_before = os.getloadavg()
    try:
        warm = config.build()  # warm the backend up on a real frame, outside the figures
        color, depth, _ = warm.render(0.0)
        warm.close()
        for _ in range(3):
            runtime.step(color, depth, previous=None)
        runtime.reset_stats()
        t0 = time.perf_counter()
        camera.start(t0)
        loop = ClosedLoop(runtime, camera, track=track_mode, smoothing=smoothing, callback=decisions.append)
        with loop:
            begin = time.perf_counter()
            while time.perf_counter() - begin < seconds:
                loop.wait(timeout=0.5)
                if progress is not None:
                    progress(time.perf_counter() - begin)
                if not loop.running:
                    break
        stats = loop.stats_dict()
    finally:
        camera.close()
    report = score(decisions, config, t0, settle_s)
    report.update(
        {
            "loop": stats,
            "smoothing": loop.smoothing.to_dict(),
            "hz": hz,
            "seconds": seconds,
            "render": render,
            "track": track_mode,
            "scene": config.to_dict(),
            "camera_skipped": camera.skipped,
            "loadavg_before": list(load_before),
            "loadavg_after": list(os.getloadavg()),
            "model": str(getattr(runtime, "model_path", "")),
            "runtime": runtime.describe(),
        }
    )
    return report


def score(decisions: List[Decision], config: SceneConfig, t0: float, settle_s: float = 1.0) -> Dict[str, Any]:
    """Tracking errors of ``decisions`` (those after the first ``settle_s`` seconds) and the series."""
    path, shape = config.path, config.shape
    rows = []
    for d in decisions:
        bx, by, yaw = path.pose(d.ready - t0)
        cx, cy, cyaw = path.pose(d.stamp - t0)
        axis, period = grasp_axis(shape, yaw)
        axis_c, _ = grasp_axis(shape, cyaw)
        rows.append(
            (
                d.ready - t0,
                bx,
                by,
                axis,
                d.smoothed.position[0],
                d.smoothed.position[1],
                d.smoothed.angle_deg,
                d.raw.position[0],
                d.raw.position[1],
                d.raw.angle_deg,
                d.action.angle_deg,
                cx,
                cy,
                axis_c,
                period,
            )
        )
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 15)
    stamps = [d.stamp - t0 for d in decisions]
    t = a[:, 0]
    period = a[0, 14] if len(a) else 180.0
    err = np.hypot(a[:, 4] - a[:, 1], a[:, 5] - a[:, 2]) * 100.0
    raw_err = np.hypot(a[:, 7] - a[:, 1], a[:, 8] - a[:, 2]) * 100.0
    cap_err = np.hypot(a[:, 7] - a[:, 11], a[:, 8] - a[:, 12]) * 100.0
    ang = np.abs([wrap(s - b, period) for s, b in zip(a[:, 6], a[:, 3])])
    raw_ang = np.abs([wrap(s - b, period) for s, b in zip(a[:, 9], a[:, 3])])
    keep = t >= t[0] + settle_s if len(t) else np.zeros(0, dtype=bool)
    steps = np.abs([wrap(y - x, 180.0) for x, y in zip(a[:-1, 6], a[1:, 6])]) if len(a) > 1 else np.zeros(0)
    raw360 = (
        np.abs([wrap(y - x, 360.0) for x, y in zip(a[:-1, 10], a[1:, 10])]) if len(a) > 1 else np.zeros(0)
    )
    moved = np.hypot(np.diff(a[:, 4]), np.diff(a[:, 5])) * 100.0 if len(a) > 1 else np.zeros(0)
    return {
        "decisions_scored": int(keep.sum()),
        "settle_s": settle_s,
        "position_error_cm": _pct(err[keep]),
        "raw_position_error_cm": _pct(raw_err[keep]),
        "raw_offset_at_capture_cm": _pct(cap_err[keep]),
        "angle_error_deg": _pct(np.asarray(ang)[keep]),
        "raw_angle_error_deg": _pct(np.asarray(raw_ang)[keep]),
        "angle_symmetry_deg": float(period),
        "raw_180_flips": int(np.sum(np.abs(raw360 - 180.0) <= 1e-6)),
        "smoothed_max_angle_step_deg": float(steps.max()) if steps.size else 0.0,
        "smoothed_max_position_step_cm": float(moved.max()) if moved.size else 0.0,
        "series": {
            "t": t.tolist(),
            "capture_t": stamps,
            "block_x": a[:, 1].tolist(),
            "block_y": a[:, 2].tolist(),
            "block_axis_deg": a[:, 3].tolist(),
            "target_x": a[:, 4].tolist(),
            "target_y": a[:, 5].tolist(),
            "target_angle_deg": a[:, 6].tolist(),
            "raw_x": a[:, 7].tolist(),
            "raw_y": a[:, 8].tolist(),
            "raw_angle_deg": a[:, 9].tolist(),
            "position_error_cm": err.tolist(),
            "angle_error_deg": list(map(float, ang)),
        },
    }


def write_png(report: Dict[str, Any], path: Union[str, Path]) -> Path:
    """Target vs block path in the table plane, and the errors over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = report["series"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5.6), gridspec_kw={"width_ratios": [1, 1.3]})
    ax0.plot(s["block_x"], s["block_y"], "-", color="0.6", lw=3, label="block centre")
    ax0.plot(s["raw_x"], s["raw_y"], ".", ms=3, color="tab:red", alpha=0.4, label="raw target")
    ax0.plot(s["target_x"], s["target_y"], "-", color="tab:blue", lw=1, label="smoothed target")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.margins(0.15)
    ax0.set_xlabel("x (m)")
    ax0.set_ylabel("y (m)")
    ax0.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=8, frameon=False)
    sc = report["scene"]["path"]
    ax0.set_title(f"{sc['kind']} at {100 * sc['speed']:.0f} cm/s, {report['scene']['shape']}")
    ax1.plot(s["t"], s["position_error_cm"], color="tab:blue", lw=1, label="position error (cm)")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("position error (cm)", color="tab:blue")
    ax2 = ax1.twinx()
    ax2.plot(s["t"], s["angle_error_deg"], color="tab:orange", lw=1, label="angle error (deg)")
    ax2.set_ylabel(f"angle error (deg, mod {report['angle_symmetry_deg']:g})", color="tab:orange")
    pe, ae, lp = report["position_error_cm"], report["angle_error_deg"], report["loop"]
    ax1.set_title(
        f"median {pe.get('median', math.nan):.2f} cm / p95 {pe.get('p95', math.nan):.2f} cm, "
        f"angle median {ae.get('median', math.nan):.1f} deg; {lp.get('decisions_per_s', 0):.1f} decisions/s",
        fontsize=9,
    )
    la = report.get("loadavg_after") or []
    head = [
        f"edgeq loop --sim: {report.get('runtime', 'model and backend not recorded')}",
        f"camera {report.get('hz', '?')} Hz for {report.get('seconds', '?')} s, "
        f"{report.get('decisions_scored', '?')} decisions scored; {report.get('machine', '')}"
        + (f"load average {la[0]:.2f} after the run" if la else ""),
    ]
    fig.suptitle("\n".join(head), fontsize=9)
    return save_figure(fig, path, dpi=110)


def format_tracking(r: Dict[str, Any]) -> str:
    """The tracking lines printed under the loop figures."""

    def f(d: Dict[str, float], unit: str) -> str:
        return (
            (
                f"median {d.get('median', math.nan):.2f} {unit}, p95 {d.get('p95', math.nan):.2f}, "
                f"max {d.get('max', math.nan):.2f}"
            )
            if d
            else "-"
        )

    return "\n".join(
        [
            f"tracking      {r['decisions_scored']} decisions after the first {r['settle_s']:g} s",
            f"  position    smoothed {f(r['position_error_cm'], 'cm')} (raw "
            f"{f(r['raw_position_error_cm'], 'cm')})",
            f"  pick offset raw target vs block at capture: {f(r['raw_offset_at_capture_cm'], 'cm')}",
            f"  angle       smoothed {f(r['angle_error_deg'], 'deg')} (raw "
            f"{f(r['raw_angle_error_deg'], 'deg')}), mod {r['angle_symmetry_deg']:g}",
            f"  jumps       raw 180-deg flips {r['raw_180_flips']}, smoothed max step "
            f"{r['smoothed_max_angle_step_deg']:.1f} deg / {r['smoothed_max_position_step_cm']:.2f} cm",
        ]
    )
