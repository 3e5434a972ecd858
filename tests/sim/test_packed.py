"""Packed scenes: touching clusters, checked with PyBullet's own distance queries."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.spec import DEFAULT_WORKSPACE
from edgeq.sim import SHAPES, SimEnv
from edgeq.sim.packed import MAX_GAP, Area, packed_layout, rest_orientation, resting
from edgeq.train import TrainConfig

CENTRE, HALF = (-0.5, 0.0), (0.174, 0.174)  # what reset_packed uses


def _rect(shape: str, x: float, y: float, yaw: float, grow: float) -> np.ndarray:
    """Footprint corners of an edgeq block at rest, from SHAPES' extents, grown by ``grow``."""
    w, d = SHAPES[shape].extent[0] / 2 + grow, SHAPES[shape].extent[1] / 2 + grow
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([(x + c * u - s * v, y + s * u + c * v) for u, v in ((w, d), (-w, d), (-w, -d), (w, -d))])


def _intersect(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            if (a @ n).max() < (b @ n).min() or (b @ n).max() < (a @ n).min():
                return False
    return True


@pytest.mark.parametrize("seed", range(20))
def test_layout_blocks_touch_without_overlap(seed: int) -> None:
    poses = packed_layout(10, sorted(SHAPES), Area(CENTRE, HALF), np.random.default_rng(seed))
    assert 2 <= len(poses) <= 10
    for shape, (x, y, z), (roll, pitch, yaw) in poses:
        assert roll == pitch == 0.0
        assert z == pytest.approx(SHAPES[shape].rest_z + 1e-4)
        assert (
            np.abs(_rect(shape, x, y, yaw, 0.0) - CENTRE) <= np.array(HALF) + 1e-9
        ).all()  # inside the square
    shrunk = [_rect(sh, x, y, yaw, -1e-4) for sh, (x, y, _), (_, _, yaw) in poses]
    grown = [_rect(sh, x, y, yaw, MAX_GAP / 2 + 1e-4) for sh, (x, y, _), (_, _, yaw) in poses]
    touching = 0
    for i in range(len(poses)):
        assert not any(_intersect(shrunk[i], shrunk[j]) for j in range(len(poses)) if j != i)
        touching += any(_intersect(grown[i], grown[j]) for j in range(len(poses)) if j != i)
    # Blocks left over when clusters no longer fit are laid loose; most are in a cluster.
    assert touching >= len(poses) - 2


def test_layout_is_seeded_and_bad_count_refused() -> None:
    a = packed_layout(10, sorted(SHAPES), Area(CENTRE, HALF), np.random.default_rng(3))
    b = packed_layout(10, sorted(SHAPES), Area(CENTRE, HALF), np.random.default_rng(3))
    assert a == b
    with pytest.raises(ValueError, match="num_objects 0"):
        packed_layout(0, sorted(SHAPES), Area(CENTRE, HALF), np.random.default_rng(3))


def test_reset_packed_settles_blocks_pressed_together() -> None:
    """After settling, PyBullet finds most blocks within 3 mm of another, none sunk into one."""
    (x0, x1), (y0, y1), _ = DEFAULT_WORKSPACE
    close, total = 0, 0
    with SimEnv(seed=0) as env:
        for seed in range(4):
            env.reset_packed(num_objects=10, seed=seed)
            cid = env._cid  # the env's PyBullet client: the test asks PyBullet itself
            bodies = [o.body for o in env.objects]
            total += len(bodies)
            for b in bodies:
                (x, y, z), _ = p.getBasePositionAndOrientation(b, physicsClientId=cid)
                assert x0 <= x <= x1 and y0 <= y <= y1 and z < 0.05  # on the table, in the workspace
                dists = [
                    pt[8]
                    for o in bodies
                    if o != b
                    for pt in p.getClosestPoints(b, o, 0.01, physicsClientId=cid)
                ]
                assert not dists or min(dists) > -0.002  # no block inside another
                close += bool(dists) and min(dists) < 0.003
    assert close >= 0.8 * total


def test_trainer_config_refuses_bad_share() -> None:
    with pytest.raises(EdgeqError, match=r"packed_share 1.5 \(valid: in \[0, 1\]\)"):
        TrainConfig(packed_share=1.5)


def _row(env: SimEnv, shape: str, n: int, turned: bool, rows: int = 1) -> tuple:
    """``rows`` x ``n`` blocks 1 mm apart at the workspace centre; the middle block's grasp point."""
    env.clear()
    w, d, z, _ = resting(shape)
    if turned:
        w, d = d, w
    for r in range(rows):
        for c in range(n):
            x, y = -0.5 + (c - (n - 1) / 2) * (w + 0.001), (r - (rows - 1) / 2) * (d + 0.001)
            env.add_object(
                shape, (x, y, z + 1e-4), rest_orientation(shape, math.pi / 2 if turned else 0.0), (1, 0, 0)
            )
    env.settle()
    return (-0.5, 0.0, 2 * z)


# The 9 cm opening and 1 cm fingers decide, by hand: the open fingers land on the neighbours of
# a block pressed between others, and a block longer than 9 cm fits the jaw only across.
GRASP_CASES = [
    ("cube", 3, False, 3, {0: False, 45: False, 90: False, 135: False}),  # centre of a 3 x 3
    ("cube", 3, False, 1, {90: True}),  # middle of a row of 3: across the row the sides are free
    ("3.obj", 3, True, 1, {0: False, 45: False, 90: False, 135: False}),  # VPG 10 cm blocks side by side
    ("3.obj", 1, False, 1, {0: False, 90: True}),  # lone: along its 10 cm no, across yes
]


@pytest.mark.parametrize("shape,n,turned,rows,expect", GRASP_CASES)
def test_what_clutter_does_to_a_grasp(shape: str, n: int, turned: bool, rows: int, expect: dict) -> None:
    with SimEnv(seed=0) as env:
        for angle, success in expect.items():
            point = _row(env, shape, n, turned, rows)
            assert env.grasp(point, math.radians(angle)).success is success, (shape, n, rows, angle)
