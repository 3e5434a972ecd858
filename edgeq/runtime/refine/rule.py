"""Which float values a refined step needs, and the decision made on them. Torch-free, Python 3.8.

The pixel rule (cells mode). Let ``M`` be the INT8 step's best Q (after the second-best rule)
and ``bound`` the file's calibrated pixel gap. Every heightmap pixel whose INT8 Q is at least
``M - bound`` is a candidate. A pixel's Q is a convex combination (bilinear weights) of at most
four coarse cells of one rotation (one coarse patch). Along each axis the pixels of a patch
are points of one segment of interpolation weights, so the bilinear Q is linear along a pixel row
and along a pixel column, and its largest value over the patch's pixels lies at one of the
patch's four extreme pixels. A patch holds a candidate exactly when one of those four pixels has
INT8 Q >= ``M - bound``, and then its corners are re-scored: exactly the cells the candidates
need (a test on the corners alone re-scored ~25 % more cells). Un-rotating is a nearest lookup,
so each heightmap-frame cell is one network output cell of that rotation (or a constant 0
outside the rotated image, exact either way). The decision is the argmax over the pixels whose
whole support was re-scored, on float values: whenever the float model's own best pixel is a
candidate (the calibrated coverage), the decision is the float model's, second-best rule included.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from ...errors import EdgeqError
from ..action import Action
from ..postprocess import Postprocessor
from .cells import check_finite, group_supports, plan_windows, rotation_equivalents
from .mode import Mode
from .rotations import RefinePolicy, rotation_scores, select_rotations

#: Stands in for a cell that was not re-scored: any pixel that leans on one loses the argmax.
UNSCORED = np.float32(-1e30)


@dataclass(frozen=True)
class StepRecord:
    """What the re-scoring stage did in one step."""

    rotations: Tuple[int, ...]  # rotations the float twin touched, best INT8 score first
    windows: int  # cell blocks re-scored
    whole: int  # rotations re-scored whole
    float_work: float  # rotation-equivalents of float work
    float_seconds: float
    threshold: Optional[float] = None  # cells mode: M - bound


def _pairs(groups: list) -> Tuple[np.ndarray, np.ndarray]:
    first = np.array([g[0] for g in groups], dtype=np.intp)
    last = np.array([g[-1] for g in groups], dtype=np.intp)
    if any(len(g) > 2 for g in groups):
        raise EdgeqError("bilinear upsampling weights span more than two coarse cells")
    return first, last


def _extremes(a: np.ndarray, g0: np.ndarray, g1: np.ndarray) -> np.ndarray:
    """``(2 G, o)``: for every support group ``(g0[i], g1[i])`` of the upsampling matrix ``a``
    ``(H, o)``, the weight rows of its two extreme pixels (least and most weight on ``g0[i]``).

    A pixel of the group interpolates between those two when the group's weight rows lie on one
    segment (bilinear weights do: w and 1 - w), so a linear function of the weights is largest at
    one of them; where the rows are not on one segment the group's rows are the two unit vectors
    instead, i.e. the patch's corners (the corner test: a superset for convex weights)."""
    o = a.shape[1]
    out = np.zeros((2 * len(g0), o), dtype=np.float32)
    for i, (u, v) in enumerate(zip(g0, g1)):
        support = np.zeros(o, dtype=bool)
        support[[u, v]] = True
        rows = a[(a[:, support] != 0).all(axis=1) & (a[:, ~support] == 0).all(axis=1)]
        if not len(rows):
            out[2 * i, u] = out[2 * i + 1, v] = 1
            continue
        lo, hi = rows[int(np.argmin(rows[:, u]))], rows[int(np.argmax(rows[:, u]))]
        span = hi[u] - lo[u]
        t = (rows[:, u] - lo[u]) / span if span > 0 else np.zeros(len(rows))
        on_segment = np.allclose(rows, lo + t[:, None] * (hi - lo), rtol=0, atol=1e-6)
        if on_segment:
            out[2 * i], out[2 * i + 1] = lo, hi
        else:
            out[2 * i, u] = out[2 * i + 1, v] = 1
    return out


def _end_weights(ends: np.ndarray, g0: np.ndarray, g1: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(2, G)`` weights of the two ends on the first and on the second coarse index of each
    group (a one-index group keeps its whole weight on the first)."""
    i = np.arange(len(g0))
    first = np.stack([ends[2 * i, g0], ends[2 * i + 1, g0]]).astype(np.float32)
    second = np.stack([ends[2 * i, g1], ends[2 * i + 1, g1]]).astype(np.float32)
    second[:, g0 == g1] = 0
    return first, second


class CellRule:
    """The pixel rule on one model's postprocessor (tables made once)."""

    def __init__(self, post: Postprocessor) -> None:
        self.post = post
        self.K, self.o = post.K, post.o
        self.r0, self.r1 = _pairs(group_supports(post.Ay))
        self.c0, self.c1 = _pairs(group_supports(post.Ax))
        o = self.o
        self._rows = np.zeros((len(self.r0), o), dtype=np.float32)
        self._rows[np.arange(len(self.r0)), self.r0] = 1
        self._rows[np.arange(len(self.r0)), self.r1] = 1
        self._cols = np.zeros((len(self.c0), o), dtype=np.float32)
        self._cols[np.arange(len(self.c0)), self.c0] = 1
        self._cols[np.arange(len(self.c0)), self.c1] = 1
        self._rows_t = np.ascontiguousarray(self._rows.T)
        self.gather = post._gather  # heightmap-frame cell -> flat network-output cell (K*o*o: outside)
        # weights of the two extreme pixel rows (columns) of every patch row (column) on its
        # first and second coarse row: (2 ends, G) each
        self._wy = _end_weights(_extremes(post.Ay, self.r0, self.r1), self.r0, self.r1)
        self._wx = _end_weights(_extremes(post.Ax, self.c0, self.c1), self.c0, self.c1)

    def patch_max(self, coarse: np.ndarray) -> np.ndarray:
        """``(2, K, Gr, Gc)``: the largest upsampled Q over the heightmap pixels of every coarse
        patch (the largest of its four extreme pixels)."""
        (ay, by), (ax, bx) = self._wy, self._wx
        top, bottom = coarse[:, :, self.r0, :], coarse[:, :, self.r1, :]
        best = None
        for e in (0, 1):
            rows = ay[e][:, None] * top + by[e][:, None] * bottom  # (2, K, Gr, o)
            left, right = rows[..., self.c0], rows[..., self.c1]
            for f in (0, 1):
                q = ax[f] * left + bx[f] * right
                best = q if best is None else np.maximum(best, q)
        return best

    def needed(self, coarse: np.ndarray, threshold: float, rotations: np.ndarray) -> np.ndarray:
        """``(K, o, o)`` network-output cells to re-score: the corners of every patch, in
        ``rotations``, with a heightmap pixel whose Q is at least ``threshold`` (either primitive).
        The test allows for float32 rounding (the patch maxima are summed in another order than
        :meth:`Postprocessor.full_q`), so it never drops a pixel within the bound."""
        slack = 8 * float(np.finfo(np.float32).eps) * max(1.0, float(np.abs(coarse).max(initial=0.0)))
        hit = (self.patch_max(coarse) >= threshold - slack).any(axis=0)  # (K, Gr, Gc)
        keep = np.zeros(self.K, dtype=bool)
        keep[np.asarray(rotations, dtype=np.intp)] = True
        hit &= keep[:, None, None]
        # heightmap frame: rows^T @ hit @ cols as two plain products (einsum's naive loop: ~1 ms)
        cells = (self._rows_t @ hit.astype(np.float32) @ self._cols) > 0
        flat = np.zeros(self.K * self.o * self.o + 1, dtype=bool)
        flat[self.gather[cells.reshape(-1)]] = True
        return flat[:-1].reshape(self.K, self.o, self.o)

    def exact_in_heightmap(self, exact: np.ndarray) -> np.ndarray:
        """``(K, o, o)`` network-output cells known exactly -> the same in the heightmap frame
        (the constant outside the rotated image is exact)."""
        flat = np.append(exact.reshape(-1), True)
        return flat[self.gather].reshape(self.K, self.o, self.o)


def pixel_q(post: Postprocessor, coarse: np.ndarray, key: Tuple[int, int, int, int]) -> float:
    """Q of one heightmap pixel ``(p, k, row, col)`` from coarse maps."""
    p, k, r, c = (int(v) for v in key)
    return float(post.Ay[r] @ coarse[p, k] @ post.Ax[c])


def pixel_gap(
    post: Postprocessor,
    coarse_int8: np.ndarray,
    key: Tuple[int, int, int, int],
    exclude: Optional[Tuple[int, int, int, int]] = None,
) -> float:
    """What the cells bound must cover: the INT8 best Q minus the INT8 Q at the float model's
    chosen pixel ``key`` (>= 0)."""
    _, best = post.best(coarse_int8, exclude)
    return max(0.0, best - pixel_q(post, coarse_int8, key))


def rotation_rank(post: Postprocessor, coarse_int8: np.ndarray, rotation: int) -> int:
    """How many rotations INT8 scores strictly above ``rotation`` (0 = its best)."""
    s = rotation_scores(post, coarse_int8)
    return int((s > s[int(rotation)]).sum())


CellsInfer = Callable[[np.ndarray], np.ndarray]  # (n, 3) windows -> (n, 2, m, m)
RotationsInfer = Callable[[np.ndarray], np.ndarray]  # rotation indices -> (k, 2, o, o)


def refined_step(
    post: Postprocessor,
    rule: Optional[CellRule],
    mode: Mode,
    net_int8: np.ndarray,
    depth: np.ndarray,
    previous: Optional[Action],
    rotations_infer: RotationsInfer,
    cells_infer: Optional[CellsInfer] = None,
    block: int = 0,
    block_cost: float = 1.0,
) -> Tuple[Action, np.ndarray, StepRecord]:
    """One refined decision on the INT8 output ``net_int8`` ``(K, 2, o, o)``.

    Returns the action, the coarse maps it was made on (float where re-scored, INT8 elsewhere)
    and a :class:`StepRecord`."""
    coarse8 = post.unrotate(net_int8)
    exclude = previous.key() if previous is not None else None
    scores = rotation_scores(post, coarse8)
    K = post.K
    if mode.kind == "rotations":
        policy = (
            RefinePolicy("adaptive", mode.k, mode.bound) if mode.adaptive else RefinePolicy("fixed", mode.k)
        )
        sel = select_rotations(scores, policy)
        windows = np.zeros((0, 3), dtype=np.intp)
        whole = [int(r) for r in sel]
        threshold = None
    elif mode.kind == "cells":
        if rule is None or cells_infer is None:
            raise EdgeqError("the cells mode needs the cells graph of the float twin")
        _, best8 = post.best(coarse8, exclude)
        threshold = best8 - float(mode.bound)
        order = np.argsort(-scores, kind="stable")[: max(1, min(mode.cap, K))]
        needed = rule.needed(coarse8, threshold, order)
        windows, whole = plan_windows(needed, block, block_cost)
    else:
        raise EdgeqError(f"refined_step needs a cells or rotations mode, not {mode.kind}")
    t0 = time.perf_counter()
    mixed = np.array(net_int8, dtype=np.float32, copy=True)
    exact = np.zeros((K, post.o, post.o), dtype=bool)
    if len(windows):
        q = np.asarray(cells_infer(windows), dtype=np.float32)
        b = block
        if q.shape != (len(windows), net_int8.shape[1], b, b):
            raise EdgeqError(
                f"cells graph returned shape {q.shape}; expected {(len(windows), net_int8.shape[1], b, b)}"
            )
        check_finite(q, "cells graph")
        for (k, i0, j0), blk in zip(windows, q):
            mixed[k, :, i0 : i0 + b, j0 : j0 + b] = blk
            exact[k, i0 : i0 + b, j0 : j0 + b] = True
    if whole:
        sel_whole = np.asarray(whole, dtype=np.intp)
        out = np.asarray(rotations_infer(sel_whole), dtype=np.float32)
        if out.shape != (len(whole),) + net_int8.shape[1:]:
            raise EdgeqError(
                f"float twin returned shape {out.shape}; expected {(len(whole),) + net_int8.shape[1:]}"
            )
        check_finite(out, "float twin")
        mixed[sel_whole] = out
        exact[sel_whole] = True
    seconds = time.perf_counter() - t0
    coarse = post.unrotate(mixed)
    touched = sorted({int(k) for k in windows[:, 0]} | set(whole), key=lambda r: (-scores[r], r))
    if mode.kind == "rotations":
        key, qv = post.best(coarse, exclude, rotations=np.asarray(whole, dtype=np.intp))
    else:
        ex = rule.exact_in_heightmap(exact)  # type: ignore[union-attr]
        masked = np.where(ex[None], coarse, UNSCORED).astype(np.float32)
        key, qv = post.best(masked, exclude)
    record = StepRecord(
        tuple(touched),
        int(len(windows)),
        len(whole),
        rotation_equivalents(len(windows), len(whole), block_cost),
        float(seconds),
        threshold,
    )
    return post.action(key, qv, depth), coarse, record
