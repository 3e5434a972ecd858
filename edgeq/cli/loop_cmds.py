"""``edgeq loop``: the closed loop (:class:`edgeq.ClosedLoop`) on a replayed log or a moving block.

``--frames DIR --hz 30``: a VPG log or ``.npz`` folder replayed as a camera (robot side: no torch,
no simulator). ``--bag FILE``: a ROS 1 ``.bag``, ROS 2 ``.db3`` / ``.mcap`` replayed (every frame, or
``--rate 1`` at its recorded rate); ``--realsense SERIAL|any|file.bag``: an Intel RealSense or its
recording; both over :mod:`edgeq.robot.sessions`, ``--record out.mcap`` writing what was seen and
decided. ``--sim --moving line|circle|hand``: one block moved along a path in the PyBullet
simulator (``edgeq.sim.moving``), scored for how closely the smoothed target follows it. Both
print the loop's figures; ``--json`` writes them, ``--plot`` a PNG of target vs block path.
Imports are inside the command, so ``edgeq --help`` stays light; Python 3.8 syntax.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import typer

from ..errors import EdgeqError
from .common import (
    backend_option,
    json_option,
    model_argument,
    plot_option,
    progress_option,
    refine_option,
    report_option,
    seed_option,
    threads_option,
)


@dataclass(frozen=True)
class Pace:
    """What a replayed or simulated loop runs to: the camera rate ``hz``, for ``seconds``, the
    ``track`` target, the ``smoothing`` options (None: the spec's) and ``advance(elapsed_s)``."""

    hz: float
    seconds: float
    track: str
    smoothing: Optional[Dict[str, Any]]
    advance: Callable[[float], None]


def _topic(name: str, what: str) -> Any:
    """``--NAME-topic`` of ``--bag``: the topic of ``what`` (None: found by its message type)."""
    return typer.Option(None, f"--{name}-topic", help=f"--bag {what} topic [found by type].")


def _smoothing(
    pos_cutoff: Optional[float],
    pos_beta: Optional[float],
    angle_cutoff: Optional[float],
    angle_beta: Optional[float],
    d_cutoff: Optional[float],
) -> Optional[Dict[str, Any]]:
    """The smoothing options given on the command line (the rest: the model spec's or defaults)."""
    pos = {
        k: v
        for k, v in (("min_cutoff", pos_cutoff), ("beta", pos_beta), ("d_cutoff", d_cutoff))
        if v is not None
    }
    ang = {
        k: v
        for k, v in (("min_cutoff", angle_cutoff), ("beta", angle_beta), ("d_cutoff", d_cutoff))
        if v is not None
    }
    out = {k: v for k, v in (("position", pos), ("angle", ang)) if v}
    return out or None


def _bar(seconds: float, enabled: bool) -> Any:
    """A progress bar over the run's seconds and the ``advance(elapsed_s)`` that moves it."""
    from ..progress import Bar

    total = max(1, int(round(seconds)))
    bar = Bar("loop (seconds)", total, enabled=enabled)
    done = [0]

    def advance(elapsed: float) -> None:
        n = min(int(elapsed), total) - done[0]
        if n > 0:
            bar.advance(n)
            done[0] += n

    return bar, advance


def _check(track: str, hz: float, smoothing: Optional[Dict[str, Any]]) -> None:
    """Refuse bad options before the model loads."""
    from ..runtime.closed_loop import TRACK_MODES
    from ..runtime.filters import Smoothing

    if track not in TRACK_MODES:
        raise EdgeqError(f"track '{track}' is not accepted; valid: {', '.join(TRACK_MODES)}")
    if not 0 < hz <= 10000:
        raise EdgeqError(f"--hz {hz!r}: camera rate is not accepted; expected a number in (0, 10000]")
    Smoothing.resolve(smoothing)


def loop_cmd(
    model: Path = model_argument(),
    backend: str = backend_option("Runtime backend (edgeq backends), e.g. openvino."),
    refine: str = refine_option(),
    frames: Optional[Path] = typer.Option(
        None, "--frames", help="VPG log or .npz folder replayed as the camera."
    ),
    sim: bool = typer.Option(False, "--sim", help="A block moving in the simulator instead of --frames."),
    moving: str = typer.Option("line", "--moving", help="--sim path: line, circle or hand."),
    speed: float = typer.Option(0.05, "--speed", help="--sim block speed, m/s."),
    shape: str = typer.Option("long_box", "--shape", help="--sim block shape (edgeq.sim.SHAPES)."),
    size: float = typer.Option(0.08, "--size", help="--sim path size, m (line half-length, circle radius)."),
    render: str = typer.Option("process", "--render", help="--sim renderer: process (own GIL) or thread."),
    hz: float = typer.Option(30.0, "--hz", help="Camera rate, frames per second."),
    seconds: float = typer.Option(20.0, "--seconds", help="How long the loop runs."),
    track: str = typer.Option("grasp", "--track", help="Target: the best grasp (paper) or the best action."),
    threads: Optional[int] = threads_option(),
    pos_cutoff: Optional[float] = typer.Option(
        None, "--pos-min-cutoff", help="One Euro position min cutoff, Hz."
    ),
    pos_beta: Optional[float] = typer.Option(None, "--pos-beta", help="One Euro position beta, Hz per m/s."),
    angle_cutoff: Optional[float] = typer.Option(
        None, "--angle-min-cutoff", help="One Euro angle min cutoff, Hz."
    ),
    angle_beta: Optional[float] = typer.Option(
        None, "--angle-beta", help="One Euro angle beta, Hz per deg/s."
    ),
    d_cutoff: Optional[float] = typer.Option(None, "--d-cutoff", help="One Euro speed cutoff, Hz (both)."),
    output: Optional[Path] = report_option(as_json=" (figures and --sim series)"),
    json_path: Optional[Path] = json_option("the figures (and --sim series)"),
    plot: Optional[Path] = plot_option("--sim: PNG of target vs block path and errors."),
    seed: int = seed_option("--sim seed of the hand path."),
    bag: Optional[Path] = typer.Option(
        None, "--bag", help="ROS 1 .bag, ROS 2 .db3 / .mcap (file or bag folder) replayed as the camera."
    ),
    realsense: Optional[str] = typer.Option(
        None, "--realsense", help="An Intel RealSense: its serial, 'any', or a RealSense .bag recording."
    ),
    color_topic: Optional[str] = _topic("color", "colour"),
    depth_topic: Optional[str] = _topic("depth", "depth"),
    info_topic: Optional[str] = _topic("info", "CameraInfo"),
    base_frame: str = typer.Option("base_link", "--base-frame", help="--bag robot base frame in /tf."),
    camera_frame: Optional[str] = typer.Option(
        None, "--camera-frame", help="--bag camera frame in /tf [the depth image's frame_id]."
    ),
    pose: Optional[Path] = typer.Option(
        None, "--pose", help="Camera pose file (VPG's camera_pose.txt, 4x4) instead of /tf."
    ),
    depth_scale_file: Optional[Path] = typer.Option(
        None,
        "--depth-scale-file",
        help="--realsense: VPG's camera_depth_scale.txt (times the device's scale).",
    ),
    slop: float = typer.Option(0.02, "--slop", help="--bag colour/depth pairing tolerance, s."),
    rate: float = typer.Option(
        0.0, "--rate", help="--bag pace: 0 = as fast as possible (every frame), 1 = recorded rate."
    ),
    rectified: bool = typer.Option(
        False, "--rectified", help="--bag images are rectified: intrinsics from CameraInfo P, D ignored."
    ),
    limit: Optional[int] = typer.Option(
        None, "--limit", help="--bag / --realsense: at most this many frames."
    ),
    record: Optional[Path] = typer.Option(
        None, "--record", help="--bag / --realsense: write what the loop saw and decided (.mcap, Foxglove)."
    ),
    decisions_bag: Optional[Path] = typer.Option(
        None, "--decisions-bag", help="--bag: a new bag beside the input: its messages and the decisions."
    ),
    width: int = typer.Option(640, "--width", help="--realsense stream width, px."),
    height: int = typer.Option(480, "--height", help="--realsense stream height, px."),
    fps: int = typer.Option(30, "--fps", help="--realsense stream rate, frames per second."),
    progress: bool = progress_option(),
) -> None:
    """Closed loop: decide on the newest frame in the background, smooth the target, report rate and
    latency."""
    if bag is not None or realsense is not None:
        if sum(v is not None and v is not False for v in (frames, sim or None, bag, realsense)) != 1:
            raise EdgeqError("give exactly one of --frames DIR, --sim, --bag FILE or --realsense SOURCE")
        return _robot(locals())
    if (frames is None) == (not sim):
        raise EdgeqError("give exactly one of --frames DIR, --sim, --bag FILE or --realsense SOURCE")
    if not seconds > 0:
        raise EdgeqError(f"--seconds {seconds!r} is not accepted; expected > 0")
    if plot is not None and not sim:
        raise EdgeqError("--plot draws the target against the block's path; it needs --sim")
    from . import preflight
    from .common import finish, report_outputs
    from .guard import guard

    guard(
        inputs=[model, frames],
        outputs={**report_outputs(output, json_path), "--plot": (plot, ".png")},
        seed=seed,
    )
    smoothing = _smoothing(pos_cutoff, pos_beta, angle_cutoff, angle_beta, d_cutoff)
    _check(track, hz, smoothing)
    preflight.backends([backend])
    preflight.plot(plot)
    block = None
    if sim:
        preflight.library("pybullet", "edgeq loop --sim (the simulator)")
        from ..sim.moving import RENDER_MODES, BlockPath

        block = BlockPath(moving, speed, size=size, seed=seed)  # bad path values fail before the model loads
        if render not in RENDER_MODES:
            raise EdgeqError(f"--render '{render}' is not accepted; valid: {', '.join(RENDER_MODES)}")
    rt = _runtime(locals())
    typer.echo(f"{rt.describe()}; camera {hz:g} Hz, {seconds:g} s, load {os.getloadavg()[0]:.2f}", err=True)
    bar, advance = _bar(seconds, progress)
    pace = Pace(hz, seconds, track, smoothing, advance)
    try:
        if sim:
            report = _sim(rt, pace, block, shape, render)
            report.setdefault("runtime", rt.describe())
            report.setdefault("hz", hz)
            report.setdefault("seconds", seconds)
            report.setdefault("machine", f"{_cpu()}, {os.cpu_count()} cores; ")
        else:
            report = _frames(rt, frames, pace)
    finally:
        bar.close()
        rt.close()
    from ..runtime.loop_stats import format_summary

    lines = [format_summary(report["loop"])]
    if sim:
        from ..sim.tracking import format_tracking

        lines.append(format_tracking(report))
    la = report["loadavg_after"]
    lines.append(
        f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"
        + (" (figures taken under load)" if la[0] > 1.5 else "")
    )
    finish("\n".join(lines), report, json_path, output)
    if plot is not None:
        from ..sim.tracking import write_png

        typer.echo(f"wrote {write_png(report, plot)}")


def _runtime(o: Dict[str, Any]) -> Any:
    """The :class:`edgeq.Runtime` of ``loop``'s options ``o`` (by name)."""
    from ..runtime import Runtime

    return Runtime(o["model"], backend=o["backend"], threads=o["threads"], refine=o["refine"])


def _robot(o: Dict[str, Any]) -> None:
    """``--bag`` / ``--realsense`` (``loop``'s options ``o``, by name): the options checked, then
    :mod:`edgeq.robot.sessions`."""
    from .common import finish, report_outputs
    from .guard import DIR, guard

    bag, realsense, track = o["bag"], o["realsense"], o["track"]
    rs_bag = Path(realsense) if realsense and realsense.lower().endswith(".bag") else None
    guard(
        inputs=[o["model"], bag, rs_bag, o["pose"], o["depth_scale_file"]],
        outputs={
            **report_outputs(o["output"], o["json_path"]),
            "--record": (o["record"], ".mcap"),
            "--decisions-bag": (o["decisions_bag"], ".bag" if str(bag).lower().endswith(".bag") else DIR),
        },
        counts={"--limit": (o["limit"], 1, 10_000_000)},
    )
    if bag is not None and not bag.exists():
        raise EdgeqError(f"--bag '{bag}' does not exist")
    if o["decisions_bag"] is not None and bag is None:
        raise EdgeqError("--decisions-bag writes beside an input bag; it needs --bag")
    if not 0 <= o["rate"] <= 1000:
        raise EdgeqError(f"--rate {o['rate']!r} is not accepted; expected 0 (as fast as possible) .. 1000")
    _check(track, 30.0, None)
    from ..robot.poses import read_depth_scale, read_pose

    cam_pose = read_pose(o["pose"]) if o["pose"] is not None else None
    from ..robot import sessions
    from . import preflight

    preflight.backends([o["backend"]])
    rate = o["rate"] or None
    rt = _runtime(o)
    typer.echo(f"{rt.describe()}; load {os.getloadavg()[0]:.2f}", err=True)
    before = os.getloadavg()
    try:
        if bag is not None:
            report = sessions.run_bag(
                rt, bag, rate=rate, record=o["record"], decisions_bag=o["decisions_bag"], limit=o["limit"],
                track=track, color_topic=o["color_topic"], depth_topic=o["depth_topic"],
                info_topic=o["info_topic"], base_frame=o["base_frame"], camera_frame=o["camera_frame"],
                pose=cam_pose, slop=o["slop"], rectified=o["rectified"],
            )  # fmt: skip
        else:
            scale = read_depth_scale(o["depth_scale_file"]) if o["depth_scale_file"] is not None else 1.0
            report = sessions.run_realsense(
                rt, str(realsense), cam_pose, rate=rate or 1.0, record=o["record"], limit=o["limit"],
                track=track, width=o["width"], height=o["height"], fps=o["fps"], depth_scale=scale,
            )  # fmt: skip
        described = rt.describe()
    finally:
        rt.close()
    report.update(runtime=described, loadavg_before=list(before), loadavg_after=list(os.getloadavg()))
    from ..robot.replay import summary

    finish(summary(report), report, o["json_path"], o["output"])


def _cpu() -> str:
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            return next(
                (line.split(":", 1)[1].strip() for line in f if line.startswith("model name")),
                platform.machine(),
            )
    except OSError:
        return platform.machine()


def _frames(rt: Any, folder: Path, pace: Pace) -> Dict[str, Any]:
    """``--frames``: the folder replayed as the camera, and the loop's figures."""
    from ..data import open_source
    from ..runtime.sources import run_replay

    source = open_source(folder)
    before = os.getloadavg()
    hz, seconds = pace.hz, pace.seconds
    loop = run_replay(
        rt, source, hz, seconds, progress=pace.advance, track=pace.track, smoothing=pace.smoothing
    )
    return {
        "loop": loop.stats_dict(),
        "smoothing": loop.smoothing.to_dict(),
        "frames": str(folder),
        "frames_count": len(source),
        "hz": hz,
        "seconds": seconds,
        "runtime": rt.describe(),
        "loadavg_before": list(before),
        "loadavg_after": list(os.getloadavg()),
    }


def _sim(rt: Any, pace: Pace, block: Any, shape: str, render: str) -> Dict[str, Any]:
    """``--sim``: a ``shape`` block moved along ``block`` (an :class:`edgeq.sim.moving.BlockPath`)
    in the simulator, rendered by ``render``, and how closely the target followed it."""
    from ..sim.moving import SceneConfig
    from ..sim.tracking import track as run_tracking

    s = rt.spec
    config = SceneConfig(block, shape, s.workspace, s.resolution, tuple(s.heightmap_size))
    return run_tracking(
        rt,
        config,
        hz=pace.hz,
        seconds=pace.seconds,
        render=render,
        smoothing=pace.smoothing,
        track_mode=pace.track,
        progress=pace.advance,
    )


def register(app: typer.Typer) -> None:
    app.command("loop")(loop_cmd)
