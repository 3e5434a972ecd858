"""One block moved kinematically across the simulated table, rendered as a camera at a fixed rate.

What the closed-loop benchmark (``edgeq loop --sim``) watches: a single block follows a path at a
set speed while :class:`edgeq.ClosedLoop` decides on the newest heightmap. The block is placed
(not pushed by physics) at its pose for each frame's capture time, so where it truly was at any
instant is known exactly: :meth:`BlockPath.pose` is a pure function of time.

Paths (``size`` is the half-length of the line, the radius of the circle and of the hand's area):

- ``line``: back and forth along x through the centre, the block's yaw fixed;
- ``circle``: round the centre, the block's long side along the direction of motion (so the
  grasp angle turns at ``speed / size`` rad/s);
- ``hand``: what a hand does to a block: moves between seeded random points with a smooth
  (minimum-jerk) profile at ``speed`` on average, turning it on the way, pausing at each point.

Rendering runs in its own thread (the loop's frame grabber renders at each camera tick) or in its
own process (``render="process"``: a child interpreter with its own PyBullet client and GIL sends
frames through a pipe), which keeps the simulator from competing with inference for the GIL.
"""

from __future__ import annotations

import base64
import math
import os
import pickle
import subprocess
import sys
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import EdgeqError, choice_error
from ..runtime.closed_loop import Frame
from ..runtime.sources import PacedSource
from ..runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from .shapes import SHAPES

PATHS = ("line", "circle", "hand")
RENDER_MODES = ("process", "thread")
HAND_PAUSE_S = 0.6  # the hand rests this long at each point
HAND_POINTS = 32


@dataclass(frozen=True)
class BlockPath:
    """Where the block is at time ``t`` (s): centre x, y (m) and yaw (rad)."""

    kind: str = "line"
    speed: float = 0.05  # m/s
    centre: Tuple[float, float] = (-0.5, 0.0)
    size: float = 0.08  # m
    yaw_deg: float = 30.0  # the line's fixed yaw; the start yaw of the others
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in PATHS:
            raise choice_error("path", self.kind, PATHS)
        if not 0 < self.speed <= 1.0:
            raise EdgeqError(f"block speed {self.speed!r} m/s is not accepted; expected (0, 1]")
        if not 0.01 <= self.size <= 0.2:
            raise EdgeqError(f"path size {self.size!r} m is not accepted; expected 0.01..0.2")

    def pose(self, t: float) -> Tuple[float, float, float]:
        cx, cy = self.centre
        yaw0 = math.radians(self.yaw_deg)
        if self.kind == "line":
            d = (self.speed * max(t, 0.0)) % (4 * self.size)  # out and back over 2 x the length
            s = d if d <= 2 * self.size else 4 * self.size - d
            return cx - self.size + s, cy, yaw0
        if self.kind == "circle":
            th = self.speed * max(t, 0.0) / self.size
            return cx + self.size * math.cos(th), cy + self.size * math.sin(th), th + math.pi / 2
        return _hand_pose(self, max(t, 0.0))


def _hand_plan(path: BlockPath) -> List[Tuple[float, float, float, float]]:
    """Waypoints (x, y, yaw, move duration to reach it) of the ``hand`` path."""
    rng = np.random.default_rng(path.seed)
    cx, cy = path.centre
    pts = [(cx, cy, math.radians(path.yaw_deg), 0.0)]
    while len(pts) < HAND_POINTS:
        r, a = path.size * math.sqrt(rng.uniform(0, 1)), rng.uniform(0, 2 * math.pi)
        x, y = cx + r * math.cos(a), cy + r * math.sin(a)
        dist = math.hypot(x - pts[-1][0], y - pts[-1][1])
        if dist < 0.03:
            continue
        pts.append((x, y, pts[-1][2] + math.radians(rng.uniform(-60, 60)), dist / path.speed))
    back = math.hypot(pts[0][0] - pts[-1][0], pts[0][1] - pts[-1][1])
    pts[0] = (pts[0][0], pts[0][1], pts[0][2], back / path.speed)  # closes the loop
    return pts


_PLANS: Dict[BlockPath, List[Tuple[float, float, float, float]]] = {}


def _hand_pose(path: BlockPath, t: float) -> Tuple[float, float, float]:
    plan = _PLANS.get(path)
    if plan is None:
        plan = _PLANS[path] = _hand_plan(path)
    period = sum(p[3] + HAND_PAUSE_S for p in plan)
    t = t % period
    for i in range(len(plan)):
        a, b = plan[i], plan[(i + 1) % len(plan)]
        if t < HAND_PAUSE_S:
            return a[0], a[1], a[2]
        t -= HAND_PAUSE_S
        if t < b[3]:
            u = t / b[3]
            s = u * u * u * (10 - 15 * u + 6 * u * u)  # minimum jerk
            yaw_b = a[2] + _wrap_pi(b[2] - a[2]) if i == len(plan) - 1 else b[2]
            return a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (yaw_b - a[2])
        t -= b[3]
    return plan[0][0], plan[0][1], plan[0][2]


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def grasp_axis(shape: str, yaw: float) -> Tuple[float, float]:
    """(angle deg, symmetry period deg) of the jaws' closing axis that grasps ``shape`` across its
    narrow side at ``yaw``; a square footprint (the cube) is the same grasp every 90 deg."""
    ex, ey, _ = SHAPES[shape].extent
    across = math.degrees(yaw) + (90.0 if ex >= ey else 0.0)
    period = 90.0 if abs(ex - ey) < 1e-6 else 180.0
    return across % period, period


class MovingBlock:
    """A :class:`edgeq.sim.SimEnv` with one block on an empty table, posed by :class:`BlockPath`."""

    def __init__(
        self,
        path: BlockPath,
        shape: str = "long_box",
        workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE,
        resolution: float = DEFAULT_RESOLUTION,
        heightmap_size: Tuple[int, int] = DEFAULT_HEIGHTMAP,
    ) -> None:
        from .world import Grid, SimEnv

        if shape not in SHAPES:
            raise choice_error("shape", shape, SHAPES)
        self.path, self.shape = path, shape
        self.env = SimEnv(seed=path.seed, num_objects=0, grid=Grid(workspace, resolution, heightmap_size))
        self.env.clear()
        x, y, yaw = path.pose(0.0)
        self._z = SHAPES[shape].rest_z
        self.obj = self.env.add_object(shape, (x, y, self._z), (0.0, 0.0, yaw), color=(0.95, 0.55, 0.17))

    def render(self, t: float) -> Tuple[np.ndarray, np.ndarray, Tuple[float, float, float]]:
        """Colour and depth heightmaps with the block at its pose for path time ``t``."""
        x, y, yaw = self.path.pose(t)
        self._place((x, y, self._z), yaw)
        color, depth = self.env.heightmap()
        return color, depth, (x, y, yaw)

    def _place(self, position: Tuple[float, float, float], yaw: float) -> None:
        """Teleport the block (kinematic: no physics step). SimEnv has no public setter yet."""
        setter = getattr(self.env, "set_pose", None)
        if setter is not None:
            setter(self.obj.name, position, (0.0, 0.0, yaw))
            return
        from .world import load_pybullet

        pb = load_pybullet()
        quat = pb.getQuaternionFromEuler((0.0, 0.0, yaw))
        pb.resetBasePositionAndOrientation(self.obj.body, position, quat, physicsClientId=self.env._cid)

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class SceneConfig:
    """Everything a renderer process needs to rebuild the scene (picklable)."""

    path: BlockPath
    shape: str = "long_box"
    workspace: Tuple[Tuple[float, float], ...] = DEFAULT_WORKSPACE
    resolution: float = DEFAULT_RESOLUTION
    heightmap_size: Tuple[int, int] = DEFAULT_HEIGHTMAP

    def build(self) -> MovingBlock:
        return MovingBlock(self.path, self.shape, self.workspace, self.resolution, self.heightmap_size)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def _frame(scene: MovingBlock, stamp: float, t0: float) -> Frame:
    color, depth, pose = scene.render(stamp - t0)
    return Frame(color, depth, stamp, meta={"t": stamp - t0, "pose": pose})


class ThreadCamera:
    """Renders in the caller's thread (the loop's grabber) at each tick of a ``hz`` camera."""

    def __init__(self, config: SceneConfig, hz: float) -> None:
        self.scene = config.build()
        self._paced = PacedSource(lambda tick, stamp: _frame(self.scene, stamp, self.t0), hz)
        self.t0 = 0.0

    def start(self, t0: float) -> None:
        self.t0 = t0

    def __call__(self) -> Optional[Frame]:
        return self._paced()

    @property
    def skipped(self) -> int:
        return self._paced.skipped

    def close(self) -> None:
        self.scene.close()


def _render_child(fd: int, payload: str) -> None:
    """The renderer process: a camera whose frames go through pipe ``fd`` until the reader closes it."""
    config, hz, t0 = pickle.loads(base64.b64decode(payload))
    conn = Connection(fd, readable=False)
    scene = config.build()
    paced = PacedSource(lambda tick, stamp: _frame(scene, stamp, t0), hz)
    try:
        conn.send(("ready", None))
        while True:
            f = paced()
            conn.send(("frame", (f.color, f.depth, f.stamp, f.meta, paced.skipped)))
    except (BrokenPipeError, EOFError, OSError):
        pass  # the loop closed its end: done
    finally:
        scene.close()
        conn.close()


class ProcessCamera:
    """Renders in a child interpreter (own PyBullet client, own GIL); frames come through a pipe.

    The child is a fresh ``python -c`` (not multiprocessing's spawn, which re-runs the parent's
    main script and so cannot start from an unguarded console script such as ``edgeq``).
    """

    def __init__(self, config: SceneConfig, hz: float) -> None:
        self.config, self.hz = config, float(hz)
        self.skipped = 0
        self._proc: Optional[subprocess.Popen] = None
        self._conn: Optional[Connection] = None
        self._closed = False

    def start(self, t0: float, timeout: float = 60.0) -> None:
        r, w = os.pipe()
        payload = base64.b64encode(pickle.dumps((self.config, self.hz, t0))).decode("ascii")
        code = f"from edgeq.sim.moving import _render_child; _render_child({w}, {payload!r})"
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # where this edgeq package is imported from
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", code],
            pass_fds=(w,),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
        )
        os.close(w)
        self._conn = Connection(r, writable=False)
        if not self._conn.poll(timeout) or self._conn.recv()[0] != "ready":
            code_ = self._proc.poll()
            self.close()
            raise EdgeqError(
                f"the simulator's renderer process did not start within {timeout:g} s"
                + (f" (exit code {code_})" if code_ is not None else "")
            )

    def __call__(self) -> Optional[Frame]:
        conn, proc = self._conn, self._proc
        if conn is None or proc is None:
            raise EdgeqError("the simulator camera is not started; call start(t0) first")
        while not self._closed:
            if conn.poll(0.2):
                try:
                    _, (color, depth, stamp, meta, skipped) = conn.recv()
                except (EOFError, OSError):
                    if self._closed:
                        return None
                    raise EdgeqError(
                        f"the simulator's renderer process died (exit code {proc.wait()})"
                    ) from None
                self.skipped = skipped
                return Frame(color, depth, stamp, meta=meta)
            if proc.poll() is not None:
                raise EdgeqError(f"the simulator's renderer process died (exit code {proc.returncode})")
        return None

    def close(self) -> None:
        """Close the pipe (the child ends at its next frame), then reap the child."""
        self._closed = True
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                self._proc.wait(2.0)
            self._proc = None


def make_camera(config: SceneConfig, hz: float, render: str = "process") -> Any:
    """A :class:`ProcessCamera` or :class:`ThreadCamera` (``start(t0)``, call for frames, ``close``)."""
    if render not in RENDER_MODES:
        raise choice_error("render mode", render, RENDER_MODES)
    return ProcessCamera(config, hz) if render == "process" else ThreadCamera(config, hz)
