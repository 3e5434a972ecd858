"""VPG's block meshes (``objects/blocks/*.obj``) as edgeq shapes, for VPG's own test cases.

A :class:`MeshShape` offers what :class:`edgeq.sim.shapes.Shape` offers the world (a convex
collision hull, a visual mesh, extents, ``curved``) plus ``triangles`` for the exact heightmap:
:func:`edgeq.sim.raster.rasterize_heightmap` rasterises a mesh's own triangles rather than a
convex hull, so a groove or chamfer shows as it is modelled.

Frames (measured, docs/sim.md "VPG's test cases"): V-REP places an imported mesh with its origin
at the bounding-box centre; its shape frame is the mesh frame, except for meshes 0, 1, 7 and 8,
whose V-REP frame has z along the mesh's x axis (:data:`FRAMES`). That is the only frame in
which the resting blocks of VPG's 11 test files lie on the table (bottom within 1.1 mm of
z = 0 for 47 of 51, 4.2 mm for the four 2.obj); poses are then XYZ Euler angles applied as
``Rx(a) Ry(b) Rz(c)`` (V-REP's convention). The 8 meshes ship with VPG's BSD-2 licence in
``edgeq/sim/objects/vpg/``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError, choice_error

#: Mesh axes -> V-REP shape axes (rows: shape x, y, z in mesh coordinates); identity if absent.
FRAMES: Dict[str, Tuple[Tuple[int, int, int], ...]] = {
    name: ((0, 0, 1), (0, -1, 0), (1, 0, 0)) for name in ("0.obj", "1.obj", "7.obj", "8.obj")
}


def vpg_objects_dir() -> Path:
    """The folder of the shipped VPG meshes (and VPG's test cases under ``test-cases/``)."""
    return Path(__file__).resolve().parent / "objects" / "vpg"


def vpg_test_cases_dir() -> Path:
    """VPG's 11 simulation test cases, unchanged (``test-10-obj-00.txt`` ...)."""
    return vpg_objects_dir() / "test-cases"


def read_obj(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (T, 3) int) of a Wavefront OBJ; polygons are fanned."""
    verts: List[List[float]] = []
    tris: List[Tuple[int, int, int]] = []
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise EdgeqError(f"cannot read mesh '{path}': {e}") from None
    for number, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(p) for p in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) for p in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
        except ValueError:
            raise EdgeqError(f"{path}:{number}: not an OBJ vertex or face line: {line.strip()!r}") from None
    v, t = np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64)
    if len(v) < 4 or len(t) < 4 or t.min() < 0 or t.max() >= len(v):
        raise EdgeqError(
            f"mesh '{path}' has no usable triangles (needs >= 4 vertices and faces with valid indices)"
        )
    return v, t


@dataclass(frozen=True)
class MeshShape:
    """A block given by a triangle mesh, in its V-REP shape frame (origin at the bbox centre)."""

    name: str
    vertices: np.ndarray = field(repr=False, compare=False)  # (V, 3) metres
    triangles: np.ndarray = field(repr=False, compare=False)  # (T, 3) indices into vertices
    collision: str = "hull"

    @classmethod
    def from_file(cls, path: Path, name: Optional[str] = None) -> MeshShape:
        name = name or path.name
        v, t = read_obj(path)
        v = v - (v.max(axis=0) + v.min(axis=0)) / 2.0
        frame = np.asarray(FRAMES.get(name, ((1, 0, 0), (0, 1, 0), (0, 0, 1))), dtype=np.float64)
        return cls(name, v @ frame.T, t)

    @property
    def curved(self) -> bool:
        """Many vertices means round sides (VPG's cylinders): give them rolling friction."""
        return len(self.vertices) > 60

    @property
    def extent(self) -> Tuple[float, float, float]:
        span = self.vertices.max(axis=0) - self.vertices.min(axis=0)
        return (float(span[0]), float(span[1]), float(span[2]))

    @property
    def rest_z(self) -> float:
        return float(-self.vertices[:, 2].min())

    def bottom(self, rotation: np.ndarray) -> float:
        """Lowest z of the mesh under ``rotation`` about its origin (a 3x3 matrix)."""
        return float((self.vertices @ rotation.T)[:, 2].min())

    def collision_vertices(self, margin: float) -> List[List[float]]:
        """Hull points pulled ``margin`` towards the origin (Bullet grows hulls by its margin)."""
        r = np.linalg.norm(self.vertices, axis=1, keepdims=True)
        return (self.vertices * (1.0 - margin / np.maximum(r, margin * 2))).tolist()

    def mesh(self) -> Tuple[List[List[float]], List[int], List[List[float]]]:
        """Flat-shaded visual mesh: three vertices per triangle with the face normal."""
        tri = self.vertices[self.triangles]  # (T, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        verts = tri.reshape(-1, 3).tolist()
        norms = np.repeat(n, 3, axis=0).tolist()
        return verts, list(range(len(verts))), norms


def is_mesh_name(name: str) -> bool:
    return name.lower().endswith(".obj")


@functools.lru_cache(maxsize=64)
def mesh_shape(name: str) -> MeshShape:
    """The shipped VPG mesh ``name`` (e.g. ``4.obj``, or a path whose file name is one)."""
    base = Path(name).name
    path = vpg_objects_dir() / base
    if not path.is_file():
        known = sorted(p.name for p in vpg_objects_dir().glob("*.obj"))
        raise EdgeqError(f"unknown mesh '{name}'; VPG's block meshes: {', '.join(known)}")
    return MeshShape.from_file(path, base)


def euler_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """V-REP's XYZ Euler angles as a rotation matrix, ``Rx(rx) Ry(ry) Rz(rz)``."""
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_x @ rot_y @ rot_z


def matrix_to_euler(m: np.ndarray) -> Tuple[float, float, float]:
    """V-REP XYZ Euler angles (a, b, c) with ``Rx(a) Ry(b) Rz(c) = m``, the inverse of
    :func:`euler_matrix`."""
    b = math.asin(max(-1.0, min(1.0, float(m[0, 2]))))
    return (math.atan2(-float(m[1, 2]), float(m[2, 2])), b, math.atan2(-float(m[0, 1]), float(m[0, 0])))


def matrix_to_quat(m: np.ndarray) -> Tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), PyBullet's order, of a rotation matrix."""
    tr = float(np.trace(m))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


def geometry(name: str) -> Any:
    """The :class:`~edgeq.sim.shapes.Shape` of an edgeq shape name, or the mesh of ``N.obj``."""
    from .shapes import SHAPES

    if name in SHAPES:
        return SHAPES[name]
    if is_mesh_name(name):
        return mesh_shape(name)
    raise choice_error("shape", name, list(SHAPES) + sorted(p.name for p in vpg_objects_dir().glob("*.obj")))


#: Block sets a random scene can be drawn from.
BLOCK_SETS = ("edgeq", "vpg")


def block_set(name: str) -> List[str]:
    """Shape names of a block set: ``edgeq`` (the seven prisms) or ``vpg`` (VPG's 8 meshes)."""
    from .shapes import SHAPES

    if name == "edgeq":
        return sorted(SHAPES)
    if name == "vpg":
        return sorted(p.name for p in vpg_objects_dir().glob("*.obj"))
    raise choice_error("block set", name, BLOCK_SETS)
