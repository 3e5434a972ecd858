"""Synthetic tabletops: deterministic, random-access, VPG-shaped, true heights."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edgeq.data.synth import SHAPES, SynthSource, _lying_round, _polygon, _tent, make_profile
from edgeq.errors import EdgeqError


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


def test_profiles_match_hand_worked_heights() -> None:
    u = np.array([0.0, 0.0, 0.0])
    v = np.array([0.0, 0.01, 0.02])
    inside, h, _ = _lying_round(0.04, 0.02, full=True)(u, v)  # cylinder r = 2 cm lying down
    assert inside.all()
    assert h == pytest.approx([0.04, 0.02 + math.sqrt(0.02**2 - 0.01**2), 0.02])
    _, h, _ = _lying_round(0.04, 0.02, full=False)(u, v)  # half-cylinder, flat side down
    assert h == pytest.approx([0.02, math.sqrt(0.02**2 - 0.01**2), 0.0], abs=1e-12)
    inside, h, _ = _tent(0.04, 0.02)(u, np.array([0.0, 0.005, 0.011]))  # triangular prism ridge
    assert h[:2] == pytest.approx([0.02 * math.sqrt(3) / 2, 0.02 * math.sqrt(3) / 4])
    assert list(inside) == [True, True, False]
    # hexagon, circumradius 18 mm: a vertex on the u axis, an edge across v at the apothem 15.59 mm
    inside, _, _ = _polygon(0.018, 6, 0.025)(np.array([0.0179, 0.0, 0.0]), np.array([0.0, 0.0155, 0.0157]))
    assert list(inside) == [True, True, False]


def test_every_shape_renders() -> None:
    rng = np.random.default_rng(0)
    assert len(SHAPES) == 7
    for shape in SHAPES:
        profile, radius = make_profile(shape, rng)
        g = np.linspace(-radius, radius, 41)
        u, v = np.meshgrid(g, g)
        inside, h, _ = profile(u, v)
        assert inside.any() and (h[inside] > 0).any()


def test_bad_count_is_refused() -> None:
    with pytest.raises(EdgeqError, match="must be >= 1"):
        SynthSource(0)
