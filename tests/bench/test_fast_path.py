"""The fast step path gives bit-identical batches and coarse maps to one remap per plane / rotation.

Reference: the straightforward implementation the fast path replaced: ``cv2.remap`` of every
(rotation, plane) with that rotation's nearest map (the maps themselves are pinned to torch's
``affine_grid``/``grid_sample`` by tests/runtime/test_reference.py), and the padded, normalised
image built in full before resampling.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from edgeq.models import default_spec
from edgeq.runtime.geometry import affine_after, cv_remap_map, nearest_map, rotation_angles
from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.preprocess import Preprocessor

SCENES = Path(__file__).resolve().parents[1] / "fixtures" / "scenes.npz"


def _scenes():  # type: ignore[no-untyped-def]
    d = np.load(SCENES)
    return list(zip(d["color"], d["depth"]))


def _reference_batch(pre: Preprocessor, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    s = pre.spec
    h, w = s.heightmap_size
    raw = np.zeros((pre.P, pre.P, 4), dtype=np.float32)
    raw[pre.top : pre.top + h, pre.left : pre.left + w, :3] = color
    raw[pre.top : pre.top + h, pre.left : pre.left + w, 3] = depth
    if pre.R != pre.P:
        raw = cv2.resize(
            raw, (pre.R, pre.R), interpolation=cv2.INTER_NEAREST if pre.R > pre.P else cv2.INTER_AREA
        )
    img = raw * pre.scale + pre.offset
    planes = np.ascontiguousarray(img.transpose(2, 0, 1))
    out = np.empty(pre.batch_shape, dtype=np.float32)
    for k, m in enumerate(pre._rotation_maps()):
        for c in range(4):
            out[k, c] = cv2.remap(
                planes[c], m, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
            )
    return out


@pytest.mark.parametrize("arch", ["fcn-160-4l", "fcn-80-5l", "fcn-320-5l"])
@pytest.mark.parametrize("align_corners", [True, False])
def test_batch_matches_a_remap_per_plane(arch: str, align_corners: bool) -> None:
    spec = dataclasses.replace(default_spec(arch), align_corners=align_corners)
    pre = Preprocessor(spec)
    assert any(code is not None for _, code, _, _ in pre._plan)  # the quarter turns are in use
    scenes = _scenes()
    if scenes[0][1].shape != tuple(spec.heightmap_size):
        pytest.skip("fixture scenes are for another heightmap size")
    for color, depth in scenes[:2]:
        ref = _reference_batch(pre, color, depth.astype(np.float32))
        np.testing.assert_allclose(pre(color, depth), ref, atol=2e-6, rtol=0)  # averaging order may differ
        a, b = pre(color, depth), pre.rotate(pre.normalized(color, depth).copy())
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_quarter_turns_are_exact_copies_of_remaps() -> None:
    """Bit for bit: each turned rotation equals the remap of its own map on the same planes."""
    pre = Preprocessor(default_spec("fcn-160-4l"))
    planes = np.random.default_rng(0).normal(size=(4, pre.R, pre.R)).astype(np.float32)
    out = pre.rotate_planes(planes)
    for k, m in enumerate(pre._rotation_maps()):
        for c in range(4):
            ref = cv2.remap(
                planes[c], m, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
            )
            assert np.array_equal(out[k, c].view(np.uint32), ref.view(np.uint32)), (k, c)


def test_turn_plan_patches_differing_pixels() -> None:
    """A map that differs from the turned one in a few pixels is patched, not silently turned."""
    from edgeq.runtime import preprocess as pp

    pre = Preprocessor(default_spec("fcn-80-5l"))
    maps = [m.copy() for m in pre._maps]
    maps[5][3, 7] = maps[5][10, 10]  # one pixel of rotation 5 samples elsewhere
    plan = pp._rotation_plan(maps, pre.R)
    base, code, m, fix = plan[5]
    assert m is None and code is not None and fix is not None and list(fix[0]) == [3 * pre.R + 7]
    pre._maps, pre._plan = maps, plan
    planes = np.random.default_rng(1).normal(size=(4, pre.R, pre.R)).astype(np.float32)
    out = pre.rotate_planes(planes)
    ref = cv2.remap(
        planes[2], maps[5], None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    assert np.array_equal(out[5, 2], ref)


def test_unrotate_matches_a_remap_per_rotation() -> None:
    for ac in (True, False):
        spec = dataclasses.replace(default_spec("fcn-160-4l"), align_corners=ac)
        post = Postprocessor(spec)
        net = np.random.default_rng(2).normal(size=post.output_shape).astype(np.float32)
        got = post.unrotate(net)
        for k, t in enumerate(rotation_angles(spec.num_rotations)):
            m = cv_remap_map(*nearest_map(affine_after(t), spec.output_size, ac), spec.output_size)
            ref = cv2.remap(
                np.ascontiguousarray(net[k].transpose(1, 2, 0)),
                m,
                None,
                cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            ).transpose(2, 0, 1)
            assert np.array_equal(got[:, k], ref)
