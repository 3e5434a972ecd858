"""The simulator: heightmap geometry, primitives, workspace tests, determinism, input errors."""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.spec import DEFAULT_HEIGHTMAP, DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from edgeq.sim import SHAPES, SimEnv, depth_changed, should_reset, spawn_scale_at
from edgeq.sim.raster import TABLE_RGB

CX, CY = -0.5005, 0.0005  # off the 2 mm cell boundaries, so a 1e-5 m creep flips no cell


@pytest.fixture(scope="module")
def env() -> Iterator[SimEnv]:
    with SimEnv(seed=0) as e:
        yield e


def one_block(env: SimEnv, shape: str = "cube", x: float = CX, y: float = CY, yaw: float = 0.0) -> str:
    env.clear()
    obj = env.add_object(shape, (x, y, SHAPES[shape].rest_z + 0.0005), (0, 0, yaw), (1.0, 0.0, 0.0))
    env.settle()
    return obj.name


def test_heightmap_is_exact_orthographic(env: SimEnv) -> None:
    # A 3 cm cube centred at (x, y): 15 x 15 cells of 2 mm, 3 cm high, red; rows are y, cols x.
    x, y = -0.6005, 0.1005
    one_block(env, "cube", x, y)
    color, depth = env.heightmap()
    assert color.shape == (*DEFAULT_HEIGHTMAP, 3) and color.dtype == np.uint8
    assert depth.shape == DEFAULT_HEIGHTMAP and depth.dtype == np.float32
    rows, cols = np.nonzero(depth > 0.001)
    assert len(rows) == 15 * 15
    row_c = (y - DEFAULT_WORKSPACE[1][0]) / DEFAULT_RESOLUTION
    col_c = (x - DEFAULT_WORKSPACE[0][0]) / DEFAULT_RESOLUTION
    assert abs(rows.mean() + 0.5 - row_c) < 0.6 and abs(cols.mean() + 0.5 - col_c) < 0.6
    assert np.allclose(depth[rows, cols], 0.03, atol=2e-4)
    assert (color[rows, cols] == (255, 0, 0)).all()
    assert (color[depth == 0] == TABLE_RGB).all()


def test_same_seed_gives_bit_identical_heightmaps() -> None:
    maps = []
    for _ in range(2):
        with SimEnv(seed=7, num_objects=6) as e:
            e.reset()
            e.push((CX - 0.06, CY, 0.0), 0.0)
            e.grasp((CX, CY, 0.03), math.pi / 2)
            maps.append(e.heightmap())
    assert np.array_equal(maps[0][0], maps[1][0]) and np.array_equal(maps[0][1], maps[1][1])
    assert (maps[0][1] > 0.005).sum() > 300  # a real scene, not two empty maps
    with SimEnv(seed=8, num_objects=6) as e:
        e.reset()
        assert not np.array_equal(e.heightmap()[1], maps[0][1])


@pytest.mark.parametrize("angle_deg", [0.0, 90.0])
def test_grasp_isolated_cube_at_centre_succeeds(env: SimEnv, angle_deg: float) -> None:
    name = one_block(env, "cube")
    r = env.grasp((CX, CY, 0.03), math.radians(angle_deg))
    assert r.success and r.object_name == name
    assert r.opening == pytest.approx(0.03, abs=0.002)  # the fingers rest on the cube's faces
    assert env.objects == [] and env.num_objects_in_workspace() == 0


def test_grasp_empty_table_fails(env: SimEnv) -> None:
    one_block(env, "cube", x=-0.3505, y=0.1505)
    r = env.grasp((CX, CY, 0.0), 0.0)
    assert not r.success and r.object_name is None and r.opening < 0.002
    assert len(env.objects) == 1


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 225.0])
def test_push_moves_cube_10cm_along_the_angle(env: SimEnv, angle_deg: float) -> None:
    a = math.radians(angle_deg)
    name = one_block(env, "cube")
    # Start just behind the cube, outside VPG's finger-wide safety window (an axis-aligned
    # 2 cm square) so the fingers go down to the table instead of onto the cube.
    back = 0.027 if angle_deg % 90 == 0 else 0.037
    r = env.push((CX - back * math.cos(a), CY - back * math.sin(a), 0.0), a)
    (x, y, _), _ = env.pose(name)
    moved = np.array([x - CX, y - CY])
    assert np.linalg.norm(moved) == pytest.approx(0.10, abs=0.015)
    assert moved @ np.array([math.cos(a), math.sin(a)]) > 0.085  # along the angle ...
    assert abs(moved @ np.array([-math.sin(a), math.cos(a)])) < 0.01  # ... not sideways
    assert r.changed and r.success and r.changed_pixels > 300


def test_push_in_free_space_changes_nothing(env: SimEnv) -> None:
    one_block(env, "cube", x=-0.3505, y=0.1505)
    r = env.push((CX, CY, 0.0), 0.0)
    assert not r.changed and r.changed_pixels == 0


def test_block_pushed_off_the_table_is_outside_workspace(env: SimEnv) -> None:
    xmax = DEFAULT_WORKSPACE[0][1]
    name = one_block(env, "cube", x=xmax - 0.02)
    assert env.objects_outside_workspace() == []
    # VPG clamps the push end to the workspace, so push from where the fingers sweep it out.
    for _ in range(3):
        env.push((xmax - 0.07, CY, 0.0), 0.0)
        if env.objects_outside_workspace():
            break
    assert env.objects_outside_workspace() == [name]
    assert env.num_objects_in_workspace() == 0
    assert env.heightmap()[1].max() == 0.0  # out of the workspace = out of the heightmap


def test_reset_spawns_in_the_shrunk_area() -> None:
    with SimEnv(seed=3, num_objects=8, spawn_scale=0.5) as e:
        e.reset()
        assert e.num_objects_in_workspace() == len(e.objects) >= 7
        xy = np.array([e.pose(o.name)[0][:2] for o in e.objects])
        # spawn half-size 0.5 * (0.224 - 0.1) = 6.2 cm, plus what settling moves
        assert np.abs(xy - [CX, CY]).max() < 0.062 + 0.05
        e.reset(num_objects=3)
        assert len(e.objects) == 3


def test_execute_runs_a_runtime_style_action(env: SimEnv) -> None:
    class Act:
        primitive, angle_deg, position = "grasp", 90.0, (CX, CY, 0.03)

    one_block(env, "cube")
    assert env.execute(Act()).success
    Act.primitive = "poke"
    with pytest.raises(EdgeqError, match="unknown primitive 'poke'.*push, grasp"):
        env.execute(Act())


def test_depth_changed_follows_vpg_thresholds() -> None:
    a = np.zeros((224, 224), np.float32)
    b = a.copy()
    b[:20, :15] = 0.02  # 300 cells: not more than 300
    assert depth_changed(a, b) == (False, 300)
    b[20, 0] = 0.02
    assert depth_changed(a, b) == (True, 301)
    b[:] = 0.005  # below 1 cm everywhere
    assert depth_changed(a, b)[1] == 0


def test_reset_rule_and_spawn_schedule() -> None:
    empty = np.zeros((224, 224), np.float32)
    full = np.full((224, 224), 0.03, np.float32)
    assert should_reset(empty, 0) and not should_reset(full, 10) and should_reset(full, 11)
    assert spawn_scale_at(0, 100) == 1.0 and spawn_scale_at(100, 100) == 0.5
    assert spawn_scale_at(50, 100) == pytest.approx(0.875)


def test_bad_arguments_are_one_line_errors() -> None:
    with pytest.raises(EdgeqError, match="num_objects must be an integer in 0..50, got -1"):
        SimEnv(num_objects=-1)
    with pytest.raises(EdgeqError, match=r"spawn_scale must be in \(0, 1.5\], got 0"):
        SimEnv(spawn_scale=0)
    with SimEnv() as e, pytest.raises(EdgeqError, match="unknown shape 'cub'; did you mean 'cube'"):
        e.add_object("cub", (CX, CY, 0.02))
