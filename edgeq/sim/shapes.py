"""The seven block shapes, each a convex prism, with exact geometry for physics and heightmaps.

Every shape is a convex polygon extruded along one axis, described once and used three ways:
the vertices become PyBullet's convex collision hull, the faces become the visual mesh, and the
half-spaces ``n . p <= d`` let the heightmap rasterizer find the exact top surface of a column.
Sizes follow VPG's toy blocks (about 2.5-5 cm). A shape's local frame has its origin at the
centroid and identity orientation is its natural resting pose, so a scenario line
``shape r g b x y rest_z 0 0 yaw`` puts a block flat on the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

import numpy as np

Polygon = List[Tuple[float, float]]

#: VPG's block colour palette (Tableau 10), RGB 0..1.
PALETTE: Tuple[Tuple[float, float, float], ...] = tuple(
    (r / 255.0, g / 255.0, b / 255.0)
    for r, g, b in (
        (78, 121, 167),
        (89, 161, 79),
        (156, 117, 95),
        (242, 142, 43),
        (237, 201, 72),
        (186, 176, 172),
        (255, 87, 89),
        (176, 122, 161),
        (118, 183, 178),
        (255, 157, 167),
    )
)


def _centred(poly: Polygon) -> Polygon:
    """Shift a CCW polygon so its area centroid is the origin (the body's centre of mass)."""
    a = cx = cy = 0.0
    for (x0, y0), (x1, y1) in zip(poly, poly[1:] + poly[:1]):
        cross = x0 * y1 - x1 * y0
        a += cross
        cx += (x0 + x1) * cross
        cy += (y0 + y1) * cross
    a *= 0.5
    cx /= 6.0 * a
    cy /= 6.0 * a
    return [(x - cx, y - cy) for x, y in poly]


def _rect(w: float, h: float) -> Polygon:
    return [(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)]


def _ngon(radius: float, n: int, phase: float = 0.0) -> Polygon:
    return [
        (radius * math.cos(phase + 2 * math.pi * i / n), radius * math.sin(phase + 2 * math.pi * i / n))
        for i in range(n)
    ]


def _half_disc(radius: float, n: int) -> Polygon:
    """Semicircle with its flat side down, CCW (angles 0..pi, then the flat edge closes it)."""
    return [(radius * math.cos(math.pi * i / n), radius * math.sin(math.pi * i / n)) for i in range(n + 1)]


@dataclass(frozen=True)
class Shape:
    """A convex prism: ``polygon`` (CCW, in the (u, v) plane) extruded ``length`` along w.

    ``lying`` False: (u, v, w) = (x, y, z), the polygon is the footprint (cube, cylinder ...).
    ``lying`` True: (u, v, w) = (x, z, y), the polygon is the upright cross-section (a prism
    resting on a side face, a half-cylinder on its flat face).
    ``collision``: "hull" (a convex hull of the vertices), or Bullet's cheaper exact primitives
    "box" and "cylinder" (the heightmap's 20-gon lies within 0.2 mm of that true circle).
    """

    name: str
    polygon: Tuple[Tuple[float, float], ...]
    length: float
    lying: bool = False
    collision: str = "hull"
    vertices: np.ndarray = field(init=False, repr=False, compare=False)
    normals: np.ndarray = field(init=False, repr=False, compare=False)  # (F, 3) outward
    offsets: np.ndarray = field(init=False, repr=False, compare=False)  # (F,) n . p <= d

    def __post_init__(self) -> None:
        poly = _centred([tuple(p) for p in self.polygon])
        half = self.length / 2.0
        verts = [self._to_xyz(u, v, w) for w in (-half, half) for u, v in poly]
        normals = [self._to_xyz(0.0, 0.0, -1.0), self._to_xyz(0.0, 0.0, 1.0)]
        offsets = [half, half]
        for (u0, v0), (u1, v1) in zip(poly, poly[1:] + poly[:1]):
            du, dv = u1 - u0, v1 - v0
            norm = math.hypot(du, dv)
            nu, nv = dv / norm, -du / norm
            normals.append(self._to_xyz(nu, nv, 0.0))
            offsets.append(nu * u0 + nv * v0)
        object.__setattr__(self, "polygon", tuple(poly))
        object.__setattr__(self, "vertices", np.asarray(verts, dtype=np.float64))
        object.__setattr__(self, "normals", np.asarray(normals, dtype=np.float64))
        object.__setattr__(self, "offsets", np.asarray(offsets, dtype=np.float64))

    def _to_xyz(self, u: float, v: float, w: float) -> Tuple[float, float, float]:
        return (u, w, v) if self.lying else (u, v, w)

    @property
    def curved(self) -> bool:
        """Round sides (cylinder, half-cylinder): such blocks can roll."""
        return len(self.polygon) > 6

    @property
    def rest_z(self) -> float:
        """Height of the centroid above the table in the natural resting pose."""
        return float(-self.vertices[:, 2].min())

    @property
    def extent(self) -> Tuple[float, float, float]:
        """Axis-aligned size (x, y, z) in metres in the resting pose."""
        span = self.vertices.max(axis=0) - self.vertices.min(axis=0)
        return (float(span[0]), float(span[1]), float(span[2]))

    def collision_vertices(self, margin: float) -> List[List[float]]:
        """Hull vertices moved ``margin`` inwards: Bullet grows a convex hull by its collision
        margin, so the grown hull matches the true shape (and the heightmap) again."""
        poly = self.polygon
        edge_normals = []
        for (u0, v0), (u1, v1) in zip(poly, poly[1:] + poly[:1]):
            norm = math.hypot(u1 - u0, v1 - v0)
            edge_normals.append(((v1 - v0) / norm, -(u1 - u0) / norm))
        inset = []
        for i, (u, v) in enumerate(poly):
            (a0, b0), (a1, b1) = edge_normals[i - 1], edge_normals[i]
            k = margin / (1.0 + a0 * a1 + b0 * b1)
            inset.append((u - k * (a0 + a1), v - k * (b0 + b1)))
        half = self.length / 2.0 - margin
        return [list(self._to_xyz(u, v, w)) for w in (-half, half) for u, v in inset]

    def mesh(self) -> Tuple[List[List[float]], List[int], List[List[float]]]:
        """Flat-shaded triangle mesh (vertices, indices, per-vertex normals) for rendering."""
        n = len(self.polygon)
        faces: List[Sequence[int]] = [list(range(n))[::-1], list(range(n, 2 * n))]
        faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
        verts: List[List[float]] = []
        norms: List[List[float]] = []
        idx: List[int] = []
        for face, normal in zip(faces, self.normals):
            base = len(verts)
            pts = self.vertices[list(face)]
            verts.extend(pts.tolist())
            norms.extend([normal.tolist()] * len(face))
            for k in range(1, len(face) - 1):
                tri = [0, k, k + 1]
                a, b, c = pts[tri[0]], pts[tri[1]], pts[tri[2]]
                if float(np.dot(np.cross(b - a, c - a), normal)) < 0:  # keep CCW seen from outside
                    tri = [0, k + 1, k]
                idx.extend(base + t for t in tri)
        return verts, idx, norms


def _build() -> Dict[str, Shape]:
    shapes = [
        Shape("cube", tuple(_rect(0.03, 0.03)), 0.03, collision="box"),
        Shape("long_box", tuple(_rect(0.05, 0.025)), 0.025, collision="box"),
        Shape("cylinder", tuple(_ngon(0.015, 20)), 0.04, collision="cylinder"),
        Shape("triangular_prism", tuple(_ngon(0.04 / math.sqrt(3), 3, math.pi / 2)), 0.03, lying=True),
        Shape("half_cylinder", tuple(_half_disc(0.025, 12)), 0.03, lying=True),
        Shape("hexagonal_prism", tuple(_ngon(0.02, 6)), 0.025),
        Shape("slab", tuple(_rect(0.05, 0.04)), 0.018, collision="box"),
    ]
    return {s.name: s for s in shapes}


#: The block shapes by name (VPG-like set: cube, long box, cylinder, triangular prism,
#: half-cylinder, hexagonal prism, slab).
SHAPES: Dict[str, Shape] = _build()
