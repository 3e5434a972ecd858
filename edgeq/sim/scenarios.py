"""Test scenarios in VPG's test-case format: one block a line, ``shape r g b x y z rx ry rz``.

The first field is an edgeq shape name from :data:`edgeq.sim.SHAPES` or one of VPG's block
meshes (``0.obj`` ... ``8.obj``, shipped in ``edgeq/sim/objects/vpg/``; a path is read by its
file name), so VPG's own test cases load unchanged. Colour is RGB in 0..1, position metres in
the robot frame (the block's centre), orientation XYZ Euler angles in radians (edgeq shapes:
PyBullet's order; VPG meshes: V-REP's ``Rx Ry Rz``, docs/sim.md). Blank lines and ``#``
comments are allowed. The 10 shipped scenarios live in this package's ``scenarios/`` folder
with PNG previews in ``scenarios/png/``; VPG's 11 in ``objects/vpg/test-cases/`` (the name
``vpg`` for the folder); any other ``.txt`` file or folder of them can be passed by path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence, Tuple

from ..errors import EdgeqError, choice_error
from ..fileio import PathLike
from .meshes import is_mesh_name, mesh_shape
from .shapes import SHAPES

FORMAT = "shape r g b x y z rx ry rz"


@dataclass(frozen=True)
class ObjectSpec:
    """One block of a scenario."""

    shape: str
    color: Tuple[float, float, float]  # RGB 0..1
    position: Tuple[float, float, float]  # metres, robot frame
    orientation: Tuple[float, float, float]  # XYZ Euler, radians


@dataclass(frozen=True)
class Scenario:
    """A named arrangement of blocks, read from ``path``."""

    name: str
    path: str
    objects: Tuple[ObjectSpec, ...]


def scenario_dir() -> Path:
    """The folder of the shipped scenarios."""
    return Path(__file__).resolve().parent / "scenarios"


def list_scenarios(folder: PathLike = "") -> List[str]:
    """Sorted scenario names (file stems) in ``folder`` (default: the shipped ones)."""
    root = Path(folder) if folder else scenario_dir()
    if not root.is_dir():
        raise EdgeqError(f"scenario folder '{folder}' does not exist")
    return sorted(p.stem for p in root.glob("*.txt"))


def resolve_scenario(name_or_path: PathLike) -> Path:
    """The file of a shipped scenario name, or an existing ``.txt`` path."""
    text = os.fspath(name_or_path)
    path = Path(text)
    if path.is_file():
        return path
    if text.endswith(".txt") or os.sep in text or "/" in text:
        raise EdgeqError(f"scenario file '{text}' does not exist")
    shipped = scenario_dir() / f"{text}.txt"
    if shipped.is_file():
        return shipped
    raise choice_error("scenario", text, list_scenarios())


def _floats(fields: Sequence[str], where: str, what: str) -> Tuple[float, ...]:
    try:
        return tuple(float(f) for f in fields)
    except ValueError:
        raise EdgeqError(f"{where}: {what} must be numbers, got {' '.join(fields)!r}") from None


def parse_scenario(name_or_path: PathLike) -> Scenario:
    """Read and check a scenario file; errors name the file and line."""
    path = resolve_scenario(name_or_path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise EdgeqError(f"cannot read scenario file '{path}': {e}") from None
    objects: List[ObjectSpec] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{path}:{number}"
        fields = line.split()
        if len(fields) != 10:
            raise EdgeqError(f"{where}: expected 10 fields '{FORMAT}', got {len(fields)}: {line!r}")
        shape = fields[0]
        if is_mesh_name(shape):
            try:
                shape = mesh_shape(shape).name
            except EdgeqError as e:
                raise EdgeqError(f"{where}: {e}") from None
        elif shape not in SHAPES:
            raise EdgeqError(f"{where}: " + str(choice_error("shape", shape, SHAPES)))
        rgb = _floats(fields[1:4], where, "r g b")
        if any(not 0.0 <= c <= 1.0 for c in rgb):
            raise EdgeqError(f"{where}: colour {rgb} out of range (r g b each in 0..1)")
        xyz = _floats(fields[4:7], where, "x y z")
        rpy = _floats(fields[7:10], where, "rx ry rz")
        objects.append(ObjectSpec(shape, rgb, xyz, rpy))  # type: ignore[arg-type]
    if not objects:
        raise EdgeqError(f"scenario file '{path}' has no objects (format: {FORMAT})")
    return Scenario(path.stem, str(path), tuple(objects))


def format_scenario(objects: Sequence[ObjectSpec]) -> str:
    """Scenario text for ``objects``, one line each, the inverse of :func:`parse_scenario`."""
    rows = []
    for o in objects:
        nums = [*o.color, *o.position, *o.orientation]
        rows.append(" ".join([o.shape] + [f"{v:.6g}" for v in nums]))
    return "\n".join(rows) + "\n"


def in_workspace(sc: Scenario, workspace: Sequence[Sequence[float]]) -> List[ObjectSpec]:
    """The blocks of ``sc`` whose (x, y) lies inside ``workspace``: VPG's test files park the
    blocks that take no part outside it (or below the table), and VPG scores only those inside."""
    (x0, x1), (y0, y1) = workspace[0], workspace[1]
    return [
        o
        for o in sc.objects
        if x0 <= o.position[0] <= x1 and y0 <= o.position[1] <= y1 and o.position[2] > -0.01
    ]
