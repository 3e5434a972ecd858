"""VPG's own test cases and block meshes: parsing, frames, exact mesh heightmaps, evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.spec import DEFAULT_WORKSPACE
from edgeq.sim import SHAPES, parse_scenario
from edgeq.sim.meshes import (
    MeshShape,
    euler_matrix,
    geometry,
    matrix_to_euler,
    matrix_to_quat,
    vpg_test_cases_dir,
)
from edgeq.sim.raster import position_to_pixel, quat_to_matrix, rasterize_heightmap
from edgeq.sim.scenarios import in_workspace

# VPG's 11 files, and the number of their blocks inside the workspace (VPG's --num_obj_complete).
CASES = sorted(vpg_test_cases_dir().glob("test-10-obj-*.txt"))


def test_all_vpg_cases_parse_with_their_meshes() -> None:
    assert len(CASES) == 11
    inside = []
    for path in CASES:
        sc = parse_scenario(path)
        assert len(sc.objects) == 10 and all(o.shape.endswith(".obj") for o in sc.objects)
        inside.append(len(in_workspace(sc, DEFAULT_WORKSPACE)))
    assert all(3 <= n <= 7 for n in inside)
    assert inside[7] == 6  # docs/design.md §5.2: VPG scores test-10-obj-07 with --num_obj_complete 6


def test_unknown_mesh_is_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "case.txt"
    bad.write_text("5.obj 1 0 0 -0.5 0 0.03 0 0 0\n")
    with pytest.raises(
        EdgeqError, match=r"case.txt:1: unknown mesh '5.obj'; VPG's block meshes: 0.obj, 1.obj"
    ):
        parse_scenario(bad)


def test_vrep_euler_convention() -> None:
    a, b, c = 0.3, -1.1, 2.2
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    m = euler_matrix(a, b, c)
    assert np.allclose(m, rx @ ry @ rz)
    assert np.allclose(matrix_to_euler(m), (a, b, c))
    assert np.allclose(quat_to_matrix(matrix_to_quat(m)), m)


def test_resting_blocks_lie_on_the_table_in_the_vrep_frame() -> None:
    """The frames of docs/sim.md: every resting block of VPG's files has its bottom at z = 0."""
    bottoms = []
    for path in CASES:
        for o in in_workspace(parse_scenario(path), DEFAULT_WORKSPACE):
            if o.position[2] < 0.04:  # not stacked
                bottoms.append(o.position[2] + geometry(o.shape).bottom(euler_matrix(*o.orientation)))
    assert len(bottoms) >= 45
    assert float(np.median(np.abs(bottoms))) < 0.0015
    assert float(np.mean(np.abs(bottoms) < 0.0015)) > 0.9


@pytest.mark.parametrize("name", ["cube", "long_box", "triangular_prism", "hexagonal_prism", "slab"])
def test_triangle_raster_matches_the_halfspace_raster(name: str) -> None:
    """The same block as half-spaces (convex raster) and as its triangle mesh: same heightmap."""
    shape = SHAPES[name]
    verts, idx, _ = shape.mesh()
    mesh = MeshShape(name, np.asarray(verts), np.asarray(idx).reshape(-1, 3))
    rng = np.random.default_rng(7)
    for _ in range(4):
        rot = euler_matrix(*rng.uniform(-math.pi, math.pi, 3))
        pos = (-0.5 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.04)
        q = matrix_to_quat(rot)
        c1, d1 = rasterize_heightmap([(shape, pos, q, (200, 10, 10))])
        c2, d2 = rasterize_heightmap([(mesh, pos, q, (200, 10, 10))])
        assert (d1 > 0).sum() > 100
        differ = np.abs(d1 - d2) > 1e-6
        assert differ.sum() <= 2, (name, int(differ.sum()))  # cell centres exactly on an edge at most
        assert np.array_equal(c1[~differ], c2[~differ])


def test_case_heightmap_by_hand() -> None:
    """test-10-obj-02: three blocks inside; the 5 cm cube 4.obj checked by hand.

    By hand: 4.obj spans +-2.5 cm on every axis (edges bevelled by 2 mm), so resting on the
    table its top is 5.0 cm high and its footprint 5 x 5 cm = 625 cells of 2 mm, whatever its yaw;
    its colour is VPG's (0.349, 0.631, 0.310) = RGB (89, 161, 79). The other two are 0.obj, whose
    tops are 5.1 cm at the given poses (their mesh's y extent)."""
    from edgeq.sim import SimEnv

    sc = parse_scenario(CASES[2])
    with SimEnv() as env:
        env.load_scenario(sc)
        assert env.num_objects_in_workspace() == 3
        color, depth = env.heightmap()
    cube = (color == (89, 161, 79)).all(axis=2)
    assert abs(int(cube.sum()) - 625) <= 25
    err = np.abs(depth[cube] - 0.050)  # 2 mm bevels round its edges, and it settles slightly tilted
    assert float(np.median(err)) < 0.001 and float(np.mean(err < 0.002)) > 0.95
    for o in in_workspace(sc, DEFAULT_WORKSPACE):
        r, c = position_to_pixel(o.position[0], o.position[1])
        assert tuple(color[r, c]) == tuple(int(round(v * 255)) for v in o.color)
        assert abs(float(depth[r, c]) - 0.050) < 0.002
    assert depth[(color == (64, 64, 64)).all(axis=2)].max() == 0.0  # empty table elsewhere


def test_evaluate_runs_a_folder_of_vpg_cases() -> None:
    from edgeq.sim.evaluate import EvalOptions, evaluate
    from tests.sim.test_evaluate import CentroidGrasp

    report = evaluate(CentroidGrasp(), EvalOptions(scenarios="vpg", runs=1, max_actions=3), progress=False)
    assert [s.name for s in report.scenarios] == [p.stem for p in CASES]
    assert [s.runs[0].num_objects for s in report.scenarios][7] == 6


def test_random_scenes_of_vpg_blocks() -> None:
    from edgeq.sim import SimEnv

    with SimEnv(seed=2, num_objects=4, blocks="vpg") as env:
        env.reset()
        assert env.objects and all(o.shape.endswith(".obj") for o in env.objects)
        color, depth = env.heightmap()
        assert (depth > 0.02).sum() > 300
        seen = {tuple(c) for c in color[depth > 0]}
        assert seen <= {o.rgb for o in env.objects}
    with pytest.raises(EdgeqError, match="block set 'vgp'"):
        SimEnv(blocks="vgp")
