"""Hand-worked decoding: a planted maximum gives the exact Action; a repeat gives the second best.

Numbers by hand (VPG spec: H = W = 224, P = 320, pad 48, o = 20, align_corners=True): output
pixel i of the x16 bilinear upsampling reads coarse position i * 19 / 319, weight
1 - |i * 19 / 319 - j| on coarse cell j. Coarse cell 10 peaks at i = 168 (10.0063, weight
0.99373), heightmap row 168 - 48 = 120.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest_runtime import vpg_reference_q_from_output
from decisions import assert_same_decision, best_key

from edgeq.models import default_spec
from edgeq.runtime.action import Action
from edgeq.runtime.postprocess import Postprocessor

SPEC = default_spec("fcn-160-4l")


def w(i: int, j: int) -> float:
    """Weight of coarse cell j on upsampled pixel i (align_corners=True, 20 -> 320)."""
    return max(0.0, 1.0 - abs(i * 19 / 319 - j))


def test_planted_max_at_rotation_0() -> None:
    post = Postprocessor(SPEC)
    net = np.zeros((16, 2, 20, 20), dtype=np.float32)
    net[0, 1, 10, 10] = 2.0  # grasp, rotation 0 (no unrotation), coarse (10, 10)
    depth = np.zeros((224, 224), dtype=np.float32)
    depth[120, 120] = 0.05
    action, _ = post.decide(net, depth)
    assert action.primitive == "grasp" and action.rotation == 0 and action.angle_deg == 0.0
    assert action.pixel == (120, 120)
    assert action.q == pytest.approx(2.0 * w(168, 10) ** 2, rel=1e-6)
    # the object under the cell is that one raised cell: its centre, x = (col + 0.5) * 0.002 - 0.724,
    # y = (row + 0.5) * 0.002 - 0.224, z = its height + zmin (-0.0001) (edgeq.runtime.target)
    assert action.position == pytest.approx((-0.483, 0.017, 0.0499), abs=1e-7)


def test_planted_max_at_90_degrees_and_second_best() -> None:
    """k = 4 (90 deg): affine_after maps output (row ro, col co) to input (row -co, col ro)
    in normalised coordinates, so input cell (10, 5) lands on coarse (5, 19 - 10 = 9)."""
    post = Postprocessor(SPEC)
    net = np.zeros((16, 2, 20, 20), dtype=np.float32)
    net[4, 0, 10, 5] = 1.0  # push
    depth = np.full((224, 224), 0.02, dtype=np.float32)
    best, _ = post.decide(net, depth)
    # coarse row 5 peaks at pixel 84 (5.0031), col 9 at 151 (8.9937): heightmap (36, 103)
    assert (best.primitive, best.rotation, best.angle_deg, best.pixel) == ("push", 4, 90.0, (36, 103))
    assert best.q == pytest.approx(w(84, 5) * w(151, 9), rel=1e-6)
    # a push starts at the chosen cell's centre; z: the highest surface around it (VPG's safe z)
    assert best.position == pytest.approx((103.5 * 0.002 - 0.724, 36.5 * 0.002 - 0.224, 0.0199), abs=1e-7)
    assert best.direction == pytest.approx((0.0, 1.0), abs=1e-12)
    # Repeating it: the next best pixel of that slice. Candidates: (84, 152): w(84,5)*w(152,9)
    # = 0.99687 * 0.94671; (83, 151): 0.94357 * 0.99373. The first wins -> heightmap (36, 104).
    second, _ = post.decide(net, depth, previous=best)
    assert second.pixel == (36, 104) and second.rotation == 4 and second.primitive == "push"
    assert second.q == pytest.approx(w(84, 5) * w(152, 9), rel=1e-6)
    assert w(84, 5) * w(152, 9) > w(83, 5) * w(151, 9)


def test_second_best_may_be_another_rotation() -> None:
    post = Postprocessor(SPEC)
    net = np.zeros((16, 2, 20, 20), dtype=np.float32)
    net[0, 1, 10, 10] = 2.0
    net[8, 0, 9, 9] = 1.999  # 180 deg: lands on coarse (10, 10) too, slightly lower
    depth = np.zeros((224, 224), dtype=np.float32)
    best, _ = post.decide(net, depth)
    second, _ = post.decide(net, depth, previous=best)
    assert best.key() == (1, 0, 120, 120)
    assert second.key() == (0, 8, 120, 120)
    assert second.angle_deg == 180.0
    assert isinstance(second, Action) and second.q == pytest.approx(1.999 * w(168, 10) ** 2, rel=1e-5)


@pytest.mark.parametrize("seed", range(6))
def test_best_and_second_best_equal_the_full_volume_argmax(seed: int) -> None:
    """On random maps: the best action is the argmax of VPG's full (2, K, H, W) Q volume (built
    by torch, in float64), the second best the argmax of that volume with the best pixel masked."""
    post = Postprocessor(SPEC)
    rng = np.random.default_rng(seed)
    net = rng.normal(size=(16, 2, 20, 20)).astype(np.float32)
    depth = rng.uniform(0, 0.05, size=(224, 224)).astype(np.float32)
    full = vpg_reference_q_from_output(SPEC, torch.from_numpy(net.astype(np.float64)))
    assert full.shape == (2, 16, 224, 224) and full.dtype == np.float64
    error = 8 * float(np.finfo(np.float32).eps) * float(np.abs(full).max())  # float32 upsampling
    want = best_key(full)
    best, _ = post.decide(net, depth)
    assert_same_decision(best.key(), full, error)
    assert best.q == pytest.approx(full[want], rel=1e-5)
    want2 = best_key(full, exclude=[want])
    second, _ = post.decide(net, depth, previous=best)
    assert_same_decision(second.key(), full, error, previous=best.key())
    assert second.q == pytest.approx(full[want2], rel=1e-5)
    # a previous action that is not the best changes nothing
    other, _ = post.decide(net, depth, previous=second)
    assert_same_decision(other.key(), full, error, previous=second.key())
