"""Synthetic tabletops: deterministic, random-access, the simulator's blocks, true heights."""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.data.synth import SynthSource, scene_bodies
from edgeq.errors import EdgeqError
from edgeq.sim.raster import quat_to_matrix, rasterize_heightmap
from edgeq.sim.shapes import SHAPES


def test_scene_is_a_pure_function_of_seed_and_index() -> None:
    a = SynthSource(6, seed=3)
    b = SynthSource(6, seed=3)
    later = a[5]  # random access: item 5 before items 0..4
    for i in range(6):
        ca, da = a[i]
        cb, db = b[i]
        assert np.array_equal(ca, cb) and np.array_equal(da, db)
    assert np.array_equal(later[1], b[5][1])
    other = SynthSource(6, seed=4)[0]
    assert not np.array_equal(other[1], a[0][1])


def test_scenes_have_vpg_format_and_plausible_heights() -> None:
    src = SynthSource(20, seed=0)
    occupied = []
    for color, depth in src:
        assert color.shape == (224, 224, 3) and color.dtype == np.uint8
        assert depth.shape == (224, 224) and depth.dtype == np.float32
        assert depth.min() == 0.0  # table cells
        assert 0.005 < depth.max() < 0.12  # blocks are 1-6 cm tall, stacks a little more
        occupied.append(float((depth > 0).mean()))
        table = depth == 0
        assert np.ptp(color[table].reshape(-1, 3), axis=0).max() == 0  # one table colour
    assert min(occupied) > 0.002 and max(occupied) < 0.5


def test_blocks_are_the_simulators_scaled_and_resting() -> None:
    """Each block is one of edgeq.sim's shapes scaled 0.9-1.15, resting on the table or a block top."""
    seen = set()
    for i in range(20):
        rng = np.random.default_rng([5, i])
        bodies = scene_bodies(rng)
        _, depth = rasterize_heightmap(bodies)
        for shape, pos, quat, rgb in bodies:
            seen.add((shape.name, abs(quat[0]) > 0.1))  # tipped 90 degrees about x or not
            ratio = np.array(shape.extent) / np.array(SHAPES[shape.name].extent)
            assert np.allclose(ratio, ratio[0]) and 0.9 <= ratio[0] <= 1.15
            verts = shape.vertices @ quat_to_matrix(quat).T + np.array(pos)
            bottom, top = verts[:, 2].min(), verts[:, 2].max()
            assert bottom == pytest.approx(0.0, abs=1e-9) or 0.01 < bottom < 0.08  # table, or stacked
            # alone, its highest cell is its top (flat tops exactly; ridges and round tops within
            # the 1 mm from a cell centre to the ridge), and in the scene nothing covers it lower
            _, alone = rasterize_heightmap([(shape, pos, quat, rgb)])
            assert top - 0.002 <= alone.max() <= top + 1e-6
            assert (depth[alone > 0] >= alone[alone > 0] - 1e-6).all()
    assert {name for name, _ in seen} == set(SHAPES)
    assert ("cylinder", True) in seen and ("triangular_prism", True) in seen


def test_bad_count_is_refused() -> None:
    with pytest.raises(EdgeqError, match="must be >= 1"):
        SynthSource(0)
