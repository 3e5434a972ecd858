"""The cells rule's whole-array stages against per-pixel and per-window references written here.

- Selection (``CellRule.needed``): every heightmap pixel whose INT8 Q (``Postprocessor.full_q``,
  one pixel at a time) is at least the threshold, in a kept rotation, has every cell of its
  bilinear support selected, and no other cell is; on hand-built maps (one bump at a corner, an
  edge, the centre; a plateau; every rotation kept or one) and random ones. The threshold keeps
  clear of every pixel by more than float32 rounding (the rule's slack is 8 ulp of the largest
  |Q|; the brute force sums in another order).
- Windows (``plan_windows``, ``cover``): the same windows, in the same order, and the same whole
  rotations as a greedy cover written here map by map, on random maps of every density (edge
  cells included); every needed cell is covered.
- Crops (``CellPlan.feeds``): each crop equals the same square cut from the batch padded with
  zeros (numpy's ``pad``), each mask the 0/1 test of its layer's rows written from the geometry;
  windows at all four edges, every rotation.
- The guarantee: writing the float maps' values into the INT8 maps at the windows' cells and at
  the whole rotations gives every pixel within the bound exactly its float Q.
"""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.runtime.postprocess import Postprocessor
from edgeq.runtime.refine.cells import CellGeometry, CellPlan, ConvGeometry, cover, plan_windows
from edgeq.runtime.refine.rule import CellRule


@pytest.fixture(scope="module")
def rule(spec) -> CellRule:  # type: ignore[no-untyped-def]
    return CellRule(Postprocessor(spec))


def support_cells(post: Postprocessor, q8: np.ndarray, threshold: float, rotations) -> np.ndarray:  # type: ignore[no-untyped-def]
    """``(K, o, o)`` network-output cells under the pixels at or above ``threshold``, pixel by pixel."""
    K, o = post.K, post.o
    want = np.zeros((K, o, o), dtype=bool)  # heightmap frame
    for _, k, y, x in zip(*np.nonzero(q8 >= threshold)):
        if k in set(int(r) for r in rotations):
            for r in np.flatnonzero(post.Ay[y]):
                for c in np.flatnonzero(post.Ax[x]):
                    want[k, r, c] = True
    out = np.zeros((K, o, o), dtype=bool)
    for k, r, c in zip(*np.nonzero(want)):
        src = int(post._gather[(k * o + r) * o + c])
        if src < K * o * o:  # inside the rotated image (outside: the constant 0, exact)
            out.reshape(-1)[src] = True
    return out


def clear_threshold(q8: np.ndarray, t: float) -> float:
    scale = max(1.0, float(np.abs(q8).max()))
    while np.abs(q8 - t).min() <= 1e-5 * scale:
        t -= 1e-4 * scale
    return t


def hand_maps(post: Postprocessor):  # type: ignore[no-untyped-def]
    """One bump under a corner, edge or centre cell of the heightmap's coarse grid (the cells whose
    weight reaches a heightmap pixel; in a rotation whose image holds that cell), then a plateau;
    the threshold half the largest Q (a tie over the plateau)."""
    K, o = post.K, post.o
    (a, b), (c0, c1) = (np.flatnonzero(m.sum(axis=0) > 0)[[0, -1]] for m in (post.Ay, post.Ax))
    mid = (a + b) // 2
    targets = [(a, c0), (a, c1), (b, c1), (b, c0), (mid, c0), (a, mid), (mid, mid)]
    for n, (r, c) in enumerate(targets):
        for k in [(n * 5 + d) % K for d in range(K)]:
            src = int(post._gather[(k * o + r) * o + c])
            if src < K * o * o:
                break
        net = np.zeros((K, 2, o, o), dtype=np.float32)
        net.reshape(K, 2, o * o)[src // (o * o), n % 2, src % (o * o)] = 1.0
        yield net, 0.5 * float(post.full_q(post.unrotate(net)).max()), [k]
    net = np.zeros((K, 2, o, o), dtype=np.float32)
    net[0, 0, 7:12, 7:12] = 1.0  # every pixel over it ties at the top
    yield net, 0.999, list(range(K))


def random_maps(post: Postprocessor, n: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(11)
    K, o = post.K, post.o
    for t in range(n):
        net = rng.normal(0.0, 0.05, (K, 2, o, o)).astype(np.float32)
        for _ in range(4):
            k, p, r, c = rng.integers(K), rng.integers(2), rng.integers(o), rng.integers(o)
            net[k, p, max(0, r - 1) : r + 2, max(0, c - 1) : c + 2] += rng.uniform(0.5, 1.0)
        q8 = post.full_q(post.unrotate(net))
        best_first = np.argsort(-q8.max(axis=(0, 2, 3)), kind="stable")  # as the rule keeps them
        yield net, float(q8.max()) - float(rng.uniform(0.01, 0.4)), best_first[: 1 + 3 * t % K]


def test_selected_cells_are_exactly_the_supports_of_the_pixels_within_the_bound(rule) -> None:  # type: ignore[no-untyped-def]
    post = rule.post
    cases = list(hand_maps(post)) + list(random_maps(post, 8))
    for n, (net, t, rotations) in enumerate(cases):
        c8 = post.unrotate(net)
        q8 = post.full_q(c8)
        threshold = clear_threshold(q8, t)
        want = support_cells(post, q8, threshold, rotations)
        assert want.any(), n
        got = rule.needed(c8, threshold, np.asarray(rotations))
        assert np.array_equal(got, want), n


def greedy_reference(needed: np.ndarray, block: int):  # type: ignore[no-untyped-def]
    """Row-major greedy cover of one map, one window at a time."""
    o = needed.shape[0]
    left = needed.copy()
    out = []
    while left.any():
        i = int(np.argwhere(left)[0][0])  # row of the first cell, row-major
        j = int(np.argwhere(left[i : i + block])[:, 1].min())  # leftmost cell of that row band
        i0, j0 = min(i, o - block), min(j, o - block)
        out.append((i0, j0))
        left[i0 : i0 + block, j0 : j0 + block] = False
    return out


@pytest.mark.parametrize("block, cost", [(4, 0.2249895857779864), (1, 0.1), (3, 0.5), (2, 1.0), (4, 0.0)])
def test_windows_are_the_greedy_cover_map_by_map(block, cost) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(block)
    for t in range(40):
        K, o = 1 + t % 16, 20
        needed = rng.random((K, o, o)) < rng.choice([0.0, 0.005, 0.03, 0.1, 0.5, 1.0])
        needed[:, o - 1, :] |= rng.random((K, o)) < 0.05  # bottom and right edge cells
        needed[:, :, o - 1] |= rng.random((K, o)) < 0.05
        want_rows, want_whole = [], []
        for k in range(K):
            if not needed[k].any():
                continue
            wins = greedy_reference(needed[k], block)
            assert cover(needed[k], block) == wins
            if len(wins) * cost >= 1.0:
                want_whole.append(k)
            else:
                want_rows += [(k, i, j) for i, j in wins]
        rows, whole = plan_windows(needed, block, cost)
        assert whole == want_whole
        assert rows.dtype == np.intp and rows.shape == (len(want_rows), 3)
        assert [tuple(int(v) for v in r) for r in rows] == want_rows
        covered = np.zeros_like(needed)
        covered[whole] = True
        for k, i, j in rows:
            covered[k, i : i + block, j : j + block] = True
        assert (covered | ~needed).all()


def small_plan() -> CellPlan:
    layers = (
        ConvGeometry(kernel=5, stride=2, pad=2, dilation=1, in_size=40, c_in=3, c_out=4),
        ConvGeometry(kernel=3, stride=1, pad=1, dilation=1, in_size=20, c_in=4, c_out=4),
        ConvGeometry(kernel=3, stride=2, pad=1, dilation=1, in_size=20, c_in=4, c_out=2),
    )
    return CellPlan(CellGeometry(layers, block=3))


def test_crops_and_masks_equal_a_zero_padded_cut() -> None:
    plan = small_plan()
    g = plan.geometry
    rng = np.random.default_rng(5)
    K, side, s, m = 4, g.input_size, plan.crop, plan.margin
    batch = rng.normal(size=(K, 3, side, side)).astype(np.float32)
    padded = np.pad(batch, ((0, 0), (0, 0), (m, m), (m, m)))
    hi = g.output_size - g.block
    edges = [(0, 0, 0), (1, 0, hi), (2, hi, 0), (3, hi, hi), (0, hi // 2, 0), (1, 0, hi // 2)]
    windows = np.array(
        edges + [tuple(rng.integers(0, [K, hi + 1, hi + 1])) for _ in range(10)], dtype=np.intp
    )
    for feed_batch in (batch, plan.padded(batch)):
        got = plan.feeds(feed_batch, windows)
        assert set(got) == set(plan.input_names())
        for w, (k, i0, j0) in enumerate(windows):
            y, x = g.origins(int(i0))[0] + m, g.origins(int(j0))[0] + m
            assert np.array_equal(got["crops"][w], padded[k, :, y : y + s, x : x + s])
        for li in plan.masked:
            side_l, size_l = plan.sides[li], g.layers[li].in_size
            for w, (_, i0, j0) in enumerate(windows):
                for name, origin, shape in (
                    (f"mask{li}_rows", i0, (1, side_l, 1)),
                    (f"mask{li}_cols", j0, (1, 1, side_l)),
                ):
                    idx = g.origins(int(origin))[li] + np.arange(side_l)
                    want = ((idx >= 0) & (idx < size_l)).astype(np.float32).reshape(shape)
                    assert got[name].shape[1:] == shape and got[name].flags.c_contiguous
                    assert np.array_equal(got[name][w], want)


def test_every_pixel_within_the_bound_gets_its_float_q(rule) -> None:  # type: ignore[no-untyped-def]
    post = rule.post
    rng = np.random.default_rng(7)
    block, cost = 4, 0.2249895857779864
    for net8, t, rotations in list(hand_maps(post)) + list(random_maps(post, 6)):
        f = (net8 + rng.normal(0.0, 0.02, net8.shape)).astype(np.float32)  # the float model
        c8 = post.unrotate(net8)
        q8 = post.full_q(c8)
        windows, whole = plan_windows(rule.needed(c8, t, np.asarray(rotations)), block, cost)
        mixed = net8.copy()
        mixed[whole] = f[whole]
        for k, i, j in windows:
            mixed[k, :, i : i + block, j : j + block] = f[k, :, i : i + block, j : j + block]
        q_mixed, q_float = post.full_q(post.unrotate(mixed)), post.full_q(post.unrotate(f))
        keep = np.zeros(post.K, dtype=bool)
        keep[np.asarray(rotations)] = True
        within = (q8 >= t) & keep[None, :, None, None]
        assert within.any()
        # a pixel's Q is a weighted sum of its own support cells: the same values, the same sums
        assert np.array_equal(q_mixed[within], q_float[within])


def test_cells_metadata_field_stride_and_crop_must_be_what_its_layers_give() -> None:
    """Hand-worked chain (k5 s2 p2, k3 s1 p1, k3 s2 p1): one output cell sees 13 input pixels
    ((1-1)*2+3 = 3, (3-1)*1+3 = 5, (5-1)*2+5 = 13), the stride is 2*1*2 = 4, and a block of 3
    cells needs a 21-pixel crop ((3-1)*2+3 = 7, (7-1)+3 = 9, (9-1)*2+5 = 21)."""
    from edgeq.errors import EdgeqError

    good = small_plan().geometry.to_dict()
    assert (good["field"], good["stride"], good["crop"]) == (13, 4, 21)
    assert CellGeometry.from_dict(dict(good), "g") == small_plan().geometry
    for name, wrong in (("field", 30), ("stride", 3), ("crop", 20)):
        with pytest.raises(EdgeqError, match=f"'{name}' is {wrong}; expected ") as e:
            CellGeometry.from_dict(dict(good, **{name: wrong}), "g")
        assert "\n" not in str(e.value)
