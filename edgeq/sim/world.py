"""The tabletop world: blocks, gripper, primitives, heightmaps (see the package docstring)."""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
import weakref
from dataclasses import dataclass
from typing import Any, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError, MissingDependency, choice_error
from ..runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE, PRIMITIVES, PUSH_LENGTH
from ..runtime.target import push_height
from . import gripper as gr
from .meshes import block_set, euler_matrix, geometry, is_mesh_name, matrix_to_euler, matrix_to_quat
from .raster import TABLE_RGB, depth_changed, position_to_pixel, rasterize_heightmap
from .results import GraspResult, PushResult, SimObject
from .scenarios import PathLike, Scenario, in_workspace, parse_scenario
from .shapes import PALETTE

Vec3 = Tuple[float, float, float]

SOLVER_ITERATIONS = 20
BLOCK_MASS = 0.1  # kg, every block
BLOCK_FRICTION = 0.5
ROLLING_FRICTION = 1e-3  # curved blocks only
COLLISION_MARGIN = 0.001  # PyBullet's default margin around convex hulls
PACKED_MARGIN = 0.05  # packed clusters stay this far inside the workspace edge
SPAWN_MARGIN = 0.1  # VPG drops blocks at least 10 cm inside the workspace edge (spawn_scale 1)
PUSH_CLEARANCE = 0.01  # fingertips this far above the local surface while pushing
GRASP_DEPTH = 0.03  # fingertips this far below the grasp point's surface ...
GRASP_MIN_Z = 0.005  # ... but never lower than this above the table
LIFT_HEIGHT = 0.10  # lift after a grasp before checking the fingers still hold a block
MOVE_SPEED = 0.4  # m/s descend / lift
PUSH_SPEED = 0.2  # m/s along the push
SETTLE_STEPS = 120  # at most this many steps (0.5 s) for the blocks to come to rest after a primitive


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level prints on fds 1 and 2 (pybullet's banner, warnings) for a block."""
    saved: List[Tuple[int, int]] = []
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
            fd = stream.fileno()
        except (AttributeError, OSError, ValueError):  # no real fd (pytest capture, notebooks)
            continue
        saved.append((fd, os.dup(fd)))
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd, _ in saved:
            os.dup2(null, fd)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)  # C stdio buffers go to /dev/null, not out later
        for fd, old in saved:
            os.dup2(old, fd)
            os.close(old)
        os.close(null)


_pb: Any = None  # the pybullet module, imported on first use (it is the optional extra "sim")


def load_pybullet() -> Any:
    """Import pybullet quietly, or say how to install it."""
    global _pb
    if _pb is None:
        try:
            with _quiet_stdout():
                import pybullet
        except ImportError:
            raise MissingDependency("pybullet", "sim", "the simulator") from None
        _pb = pybullet
    return _pb


def _disconnect(client: int) -> None:
    """Close a physics client; pybullet prints its banner when a client closes at exit."""
    with _quiet_stdout():
        _pb.disconnect(physicsClientId=client)


@dataclass(frozen=True)
class Grid:
    """The heightmap a :class:`SimEnv` renders: its ``workspace`` ((x), (y), (z) bounds, metres),
    ``resolution`` (metres per cell) and ``heightmap_size`` (rows, cols); :meth:`of` a model spec."""

    workspace: Sequence[Sequence[float]] = DEFAULT_WORKSPACE
    resolution: float = DEFAULT_RESOLUTION
    heightmap_size: Tuple[int, int] = DEFAULT_HEIGHTMAP

    @classmethod
    def of(cls, spec: Any) -> Grid:
        """The grid of ``spec`` (a :class:`~edgeq.runtime.spec.ModelSpec`): what the model sees."""
        return cls(spec.workspace, spec.resolution, spec.heightmap_size)


class SimEnv:
    """A seeded PyBullet DIRECT tabletop; the same seed and calls give bit-identical states.
    ``grid``: the heightmap it renders (None: the default grid)."""

    def __init__(
        self,
        seed: int = 0,
        num_objects: int = 10,
        spawn_scale: float = 1.0,
        grid: Optional[Grid] = None,
        blocks: str = "edgeq",
    ) -> None:
        grid = grid or Grid()
        self.workspace = tuple(tuple(float(v) for v in pair) for pair in grid.workspace)
        self.resolution = float(grid.resolution)
        self.heightmap_size = (int(grid.heightmap_size[0]), int(grid.heightmap_size[1]))
        self.num_objects = self._check_count(num_objects)
        self.spawn_scale = self._check_scale(spawn_scale)
        self.block_names = block_set(blocks)  # what reset() drops: edgeq's shapes or VPG's meshes
        self._rng = np.random.default_rng(seed)
        load_pybullet()
        with _quiet_stdout():
            self._cid: int = _pb.connect(_pb.DIRECT)
        self._finalizer = weakref.finalize(self, _disconnect, self._cid)
        self.objects: List[SimObject] = []
        self._build_world()

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Disconnect the physics client (idempotent; also runs at exit, quietly)."""
        self._finalizer()
        self._cid = -1

    @staticmethod
    def _check_count(n: int) -> int:
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or not 0 <= n <= 50:
            raise EdgeqError(f"num_objects must be an integer in 0..50, got {n!r}")
        return int(n)

    @staticmethod
    def _check_scale(s: float) -> float:
        if not 0.0 < float(s) <= 1.5:
            raise EdgeqError(f"spawn_scale must be in (0, 1.5], got {s!r}")
        return float(s)

    def _build_world(self) -> None:
        """Fresh physics state: table, floor, gripper; no blocks."""
        p, kw = _pb, {"physicsClientId": self._cid}
        p.resetSimulation(**kw)
        p.setPhysicsEngineParameter(
            fixedTimeStep=gr.DT, numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1, **kw
        )
        p.setGravity(0, 0, -9.81, **kw)
        (x0, x1), (y0, y1), _ = self.workspace
        half = ((x1 - x0) / 2 + 0.05, (y1 - y0) / 2 + 0.05, 0.02)
        centre = ((x0 + x1) / 2, (y0 + y1) / 2, -0.02)
        rgba = [c / 255.0 for c in TABLE_RGB] + [1.0]
        table = p.createMultiBody(
            0,
            p.createCollisionShape(p.GEOM_BOX, halfExtents=half, **kw),
            p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, **kw),
            basePosition=centre,
            **kw,
        )
        p.changeDynamics(table, -1, lateralFriction=BLOCK_FRICTION, **kw)
        floor = p.createCollisionShape(p.GEOM_PLANE, **kw)
        p.createMultiBody(0, floor, basePosition=(0, 0, -0.5), **kw)
        self._gripper = gr.Gripper(p, self._cid, park=(x0 - 0.4, y1 + 0.4, 0.6))
        self.objects = []
        self._count = 0

    def clear(self) -> None:
        """Empty table: a fresh physics state with no blocks (for hand-built scenes)."""
        self._build_world()

    # -- blocks ------------------------------------------------------------------------------
    def add_object(
        self,
        shape: str,
        position: Sequence[float],
        orientation: Sequence[float] = (0, 0, 0),
        color: Optional[Sequence[float]] = None,
    ) -> SimObject:
        """Create a block at ``position`` with XYZ Euler ``orientation``, RGB 0..1 ``color``.

        ``shape`` is an edgeq shape (PyBullet's Euler order) or a VPG mesh ``N.obj``, whose
        ``orientation`` is V-REP's ``Rx Ry Rz`` (docs/sim.md)."""
        geo = geometry(shape)
        rgb01 = tuple(color) if color is not None else PALETTE[int(self._rng.integers(len(PALETTE)))]
        p, kw = _pb, {"physicsClientId": self._cid}
        verts, idx, norms = geo.mesh()
        if geo.collision == "box":  # Bullet's box keeps its margin inside: exact, and cheaper
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[e / 2 for e in geo.extent], **kw)
        elif geo.collision == "cylinder":
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=geo.extent[0] / 2, height=geo.length, **kw)
        else:
            col = p.createCollisionShape(p.GEOM_MESH, vertices=geo.collision_vertices(COLLISION_MARGIN), **kw)
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=verts, indices=idx, normals=norms, rgbaColor=list(rgb01) + [1.0], **kw
        )
        if is_mesh_name(shape):
            orn = matrix_to_quat(euler_matrix(*(float(a) for a in orientation)))
        else:
            orn = p.getQuaternionFromEuler([float(a) for a in orientation])
        body = p.createMultiBody(
            BLOCK_MASS, col, vis, basePosition=[float(v) for v in position], baseOrientation=orn, **kw
        )
        if geo.curved:  # rolling friction stops round blocks rolling for ever; costly, so only them
            p.changeDynamics(
                body,
                -1,
                lateralFriction=BLOCK_FRICTION,
                rollingFriction=ROLLING_FRICTION,
                spinningFriction=ROLLING_FRICTION,
                **kw,
            )
        else:
            p.changeDynamics(body, -1, lateralFriction=BLOCK_FRICTION, **kw)
        rgb = tuple(int(round(c * 255)) for c in rgb01)
        obj = SimObject(f"{shape}#{self._count}", shape, rgb, body)  # type: ignore[arg-type]
        self._count += 1
        self.objects.append(obj)
        return obj

    def remove_object(self, name: str) -> None:
        """Take a block out of the scene (a grasped block is handed away, as VPG does)."""
        for obj in self.objects:
            if obj.name == name:
                _pb.removeBody(obj.body, physicsClientId=self._cid)
                self.objects.remove(obj)
                return
        raise choice_error("object", name, [o.name for o in self.objects])

    def pose(self, name: str) -> Tuple[Vec3, Tuple[float, float, float, float]]:
        """Position (centroid) and quaternion (x, y, z, w) of a block."""
        for obj in self.objects:
            if obj.name == name:
                pos, orn = _pb.getBasePositionAndOrientation(obj.body, physicsClientId=self._cid)
                return tuple(pos), tuple(orn)  # type: ignore[return-value]
        raise choice_error("object", name, [o.name for o in self.objects])

    def settle(self, max_steps: int = 480, tol: float = 2e-3) -> int:
        """Step until every block is nearly still (checked every 8 steps); returns steps taken."""
        steps = 0
        while steps < max_steps:
            self._gripper.step(8)
            steps += 8
            moving = False
            for obj in self.objects:
                lin, ang = _pb.getBaseVelocity(obj.body, physicsClientId=self._cid)
                if max(map(abs, lin)) > tol or max(map(abs, ang)) > 10 * tol:
                    moving = True
                    break
            if not moving:
                break
        return steps

    def reset(
        self,
        num_objects: Optional[int] = None,
        spawn_scale: Optional[float] = None,
        seed: Optional[int] = None,
    ) -> None:
        """New random scene (VPG add_objects): blocks dropped one by one in the spawn square.

        The spawn square is centred on the workspace with half-size ``spawn_scale`` x (workspace
        half-size - 10 cm); blocks that bounce out of the workspace are removed.
        """
        self._new_scene(num_objects, spawn_scale, seed)
        (x0, x1), (y0, y1), _ = self.workspace
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        hx = self.spawn_scale * ((x1 - x0) / 2 - SPAWN_MARGIN)
        hy = self.spawn_scale * ((y1 - y0) / 2 - SPAWN_MARGIN)
        names = self.block_names
        top = 0.0
        for _ in range(self.num_objects):
            shape = names[int(self._rng.integers(len(names)))]
            x, y = cx + self._rng.uniform(-hx, hx), cy + self._rng.uniform(-hy, hy)
            rpy = self._rng.uniform(0.0, 2 * math.pi, size=3)
            self.add_object(shape, (x, y, top + 0.06), rpy)
            self._gripper.step(48)
            top = self._top_height()
        self._settle_scene()

    def _new_scene(
        self, num_objects: Optional[int], spawn_scale: Optional[float], seed: Optional[int]
    ) -> None:
        """Take the scene options given, reseed, and rebuild an empty world."""
        if num_objects is not None:
            self.num_objects = self._check_count(num_objects)
        if spawn_scale is not None:
            self.spawn_scale = self._check_scale(spawn_scale)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._build_world()

    def _settle_scene(self) -> None:
        """Let the new blocks come to rest, then drop those outside the workspace."""
        self.settle()
        for name in self.objects_outside_workspace():
            self.remove_object(name)

    def reset_packed(self, num_objects: Optional[int] = None, seed: Optional[int] = None) -> None:
        """New packed scene (``edgeq.sim.packed``): the blocks in 1-3 clusters of touching rows,
        each inside the workspace less a ``PACKED_MARGIN`` border, then settled; blocks outside
        the workspace are removed. There is no spawn schedule: clusters are clutter already."""
        from .packed import Area, packed_layout

        self._new_scene(num_objects, None, seed)
        (x0, x1), (y0, y1), _ = self.workspace
        half = ((x1 - x0) / 2 - PACKED_MARGIN, (y1 - y0) / 2 - PACKED_MARGIN)
        for shape, position, orientation in packed_layout(
            self.num_objects, self.block_names, Area(((x0 + x1) / 2, (y0 + y1) / 2), half), self._rng
        ):
            self.add_object(shape, position, orientation)
        self._settle_scene()

    def load_scenario(
        self,
        scenario: Union[PathLike, Scenario],
        jitter_m: float = 0.0,
        jitter_rad: float = 0.0,
        seed: Optional[int] = None,
    ) -> Scenario:
        """Replace the scene by a scenario (name, file or parsed), then let it settle.

        ``jitter_m`` / ``jitter_rad`` shift each block's x, y and yaw uniformly by up to that
        much (drawn from the env's RNG): the simulator is deterministic, so repeated evaluation
        runs of one scenario differ only through this.
        """
        sc = scenario if isinstance(scenario, Scenario) else parse_scenario(scenario)
        self._new_scene(None, None, seed)
        for o in in_workspace(sc, self.workspace):
            dx, dy = self._rng.uniform(-jitter_m, jitter_m, size=2) if jitter_m > 0 else (0.0, 0.0)
            dyaw = self._rng.uniform(-jitter_rad, jitter_rad) if jitter_rad > 0 else 0.0
            x, y, z = o.position
            rx, ry, rz = o.orientation
            if is_mesh_name(o.shape):  # V-REP's Rx Ry Rz: the yaw jitter turns about world z
                rot = euler_matrix(0.0, 0.0, dyaw) @ euler_matrix(rx, ry, rz)
                (rx, ry, rz), dyaw = matrix_to_euler(rot), 0.0
                z = max(z, -geometry(o.shape).bottom(rot) + 1e-4)  # never start inside the table
            self.add_object(o.shape, (x + dx, y + dy, z), (rx, ry, rz + dyaw), o.color)
        self.settle()
        return sc

    # -- observation -------------------------------------------------------------------------
    def _bodies(self) -> List[Tuple[Any, Vec3, Any, Tuple[int, int, int]]]:
        out = []
        for obj in self.objects:
            pos, orn = _pb.getBasePositionAndOrientation(obj.body, physicsClientId=self._cid)
            out.append((geometry(obj.shape), pos, orn, obj.rgb))
        return out

    def heightmap(self) -> Tuple[np.ndarray, np.ndarray]:
        """Colour uint8 (H, W, 3) RGB and depth float32 (H, W), metres above the table."""
        return rasterize_heightmap(self._bodies(), self.workspace, self.resolution, self.heightmap_size)

    def _top_height(self) -> float:
        tops = [0.0]
        for obj in self.objects:
            (_, _, _), (_, _, zmax) = _pb.getAABB(obj.body, physicsClientId=self._cid)
            tops.append(zmax)
        return float(max(tops))

    def objects_outside_workspace(self) -> List[str]:
        """Names of blocks whose centroid left the workspace in x or y, or fell below the table."""
        (x0, x1), (y0, y1), _ = self.workspace
        out = []
        for obj in self.objects:
            (x, y, z), _ = _pb.getBasePositionAndOrientation(obj.body, physicsClientId=self._cid)
            if not (x0 <= x <= x1 and y0 <= y <= y1) or z < -0.01:
                out.append(obj.name)
        return out

    def num_objects_in_workspace(self) -> int:
        return len(self.objects) - len(self.objects_outside_workspace())

    def camera_image(self, width: int = 640, height: int = 480) -> np.ndarray:
        """A perspective RGB picture of the table (TinyRenderer), uint8 (height, width, 3)."""
        (x0, x1), (y0, y1), _ = self.workspace
        c = ((x0 + x1) / 2, (y0 + y1) / 2, 0.0)
        view = _pb.computeViewMatrix((c[0] + 0.45, c[1], 0.55), c, (0, 0, 1), physicsClientId=self._cid)
        proj = _pb.computeProjectionMatrixFOV(55, width / height, 0.05, 3.0, physicsClientId=self._cid)
        img = _pb.getCameraImage(
            width,
            height,
            view,
            proj,
            renderer=_pb.ER_TINY_RENDERER,
            lightDirection=(0.3, 0.5, 1.0),
            physicsClientId=self._cid,
        )
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (height, width, 4))
        return np.ascontiguousarray(rgba[:, :, :3])

    # -- primitives --------------------------------------------------------------------------
    def push(self, position: Sequence[float], angle_rad: float) -> PushResult:
        """Push 10 cm along ``angle_rad`` from ``position`` with the closed fingers (VPG).

        The fingertips go down to ``PUSH_CLEARANCE`` above the highest surface in a finger-wide
        window around the start (VPG's safe z, ``edgeq.runtime.target.push_height``: the z an
        :class:`Action` push already carries), or above ``position``'s z if that is higher, then
        move straight; the end point is clamped to the workspace as in VPG.
        """
        t0 = time.perf_counter()
        x, y = float(position[0]), float(position[1])
        _, before = self.heightmap()
        r, c = position_to_pixel(x, y, self.workspace, self.resolution)
        z = (
            max(push_height(before, r, c, self.resolution, gr.FINGER_WIDTH / 2), float(position[2]), 0.0)
            + PUSH_CLEARANCE
        )
        (x0, x1), (y0, y1), _ = self.workspace
        ex = min(max(x + PUSH_LENGTH * math.cos(angle_rad), x0), x1)
        ey = min(max(y + PUSH_LENGTH * math.sin(angle_rad), y0), y1)
        g = self._gripper
        g.teleport((x, y, self._top_height() + 0.02), angle_rad, 0.0)
        start = g.move((x, y, z), MOVE_SPEED, stop_when_blocked=True)
        g.move((ex, ey, start[2]), PUSH_SPEED)
        end = g.position()
        g.teleport(g.park_position, 0.0, gr.MAX_HALF_OPENING)  # out of the scene; nothing held
        self.settle(max_steps=SETTLE_STEPS)
        changed, count = depth_changed(before, self.heightmap()[1])
        ms = (time.perf_counter() - t0) * 1000.0
        return PushResult(changed, count, start, (end[0], end[1], start[2]), float(angle_rad), ms)

    def grasp(self, position: Sequence[float], angle_rad: float) -> GraspResult:
        """Descend with the jaw axis at ``angle_rad``, close, lift; a held block is removed.

        Fingertips go to ``GRASP_DEPTH`` below the point's surface (not under ``GRASP_MIN_Z``);
        success needs both fingers touching the same block after the lift and an opening wider
        than 2 mm, read from the simulated joints.
        """
        t0 = time.perf_counter()
        x, y, z = (float(v) for v in position)
        g = self._gripper
        tip = max(z - GRASP_DEPTH, GRASP_MIN_Z)
        g.teleport((x, y, self._top_height() + 0.02), angle_rad, gr.MAX_HALF_OPENING)
        at = g.move((x, y, tip), MOVE_SPEED, stop_when_blocked=True)
        g.set_fingers(0.0)
        g.step(int(gr.MAX_HALF_OPENING / gr.FINGER_SPEED / gr.DT) + 12)
        g.move((at[0], at[1], at[2] + LIFT_HEIGHT), MOVE_SPEED, settle=16)
        opening = g.opening()
        held = g.held_body([o.body for o in self.objects]) if opening > gr.MIN_HOLD_WIDTH else None
        name = next((o.name for o in self.objects if o.body == held), None)
        if name is not None:
            self.remove_object(name)
        g.teleport(g.park_position, 0.0, gr.MAX_HALF_OPENING)
        self.settle(max_steps=SETTLE_STEPS)
        ms = (time.perf_counter() - t0) * 1000.0
        return GraspResult(name is not None, opening, name, at, float(angle_rad), ms)

    def execute(self, action: Any) -> Union[PushResult, GraspResult]:
        """Run an :class:`edgeq.Runtime` action (``primitive``, ``position``, ``angle_deg``)."""
        prim = getattr(action, "primitive", None)
        if prim not in PRIMITIVES:
            raise choice_error("primitive", prim, PRIMITIVES)
        angle = math.radians(float(action.angle_deg))
        if prim == "push":
            return self.push(action.position, angle)
        return self.grasp(action.position, angle)
