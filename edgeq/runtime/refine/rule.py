"""Which float values a refined step needs, and the decision made on them (docs/design.md §6.4,
§6.5). Torch-free, Python 3.8.

The pixel rule (cells mode): every heightmap pixel whose INT8 Q is at least ``M - bound`` (``M``:
the INT8 best after the second-best rule) is a candidate; a coarse patch holds one exactly when
one of its four extreme pixels does, and then its corners are re-scored; the decision is the
argmax over the pixels whose whole support was re-scored, on float values. The rotation rule
(rotations mode): the float twin re-scores the ``k`` best rotations by INT8 score, or those within
the rotation ``bound`` (at most ``k``). Both rules' bound and cap are split-conformal quantiles of
what held-out policy states measure (:func:`bound_from_gaps`, :func:`cap_from_ranks`,
:func:`cells_rule`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional, Tuple

import numpy as np

from ...errors import EdgeqError
from ..action import Action
from ..postprocess import Postprocessor
from .cells import plan_windows
from .mode import Mode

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


def _groups(a: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The distinct supports of an upsampling matrix's rows (every output pixel row is a convex
    combination of the coarse rows of one of them), as their first and last coarse index."""
    groups = list({tuple(np.flatnonzero(row).tolist()): None for row in a})
    if any(len(g) > 2 for g in groups):
        raise EdgeqError("bilinear upsampling weights span more than two coarse cells")
    return np.array([g[0] for g in groups], dtype=np.intp), np.array([g[-1] for g in groups], dtype=np.intp)


def _support(g0: np.ndarray, g1: np.ndarray, o: int) -> np.ndarray:
    """``(G, o)`` 0/1: which coarse indices each group uses."""
    out = np.zeros((len(g0), o), dtype=np.float32)
    out[np.arange(len(g0)), g0] = 1
    out[np.arange(len(g0)), g1] = 1
    return out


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
        self.r0, self.r1 = _groups(post.Ay)
        self.c0, self.c1 = _groups(post.Ax)
        self._rows_t = np.ascontiguousarray(_support(self.r0, self.r1, self.o).T)
        self._cols = _support(self.c0, self.c1, self.o)
        self.gather = post._gather  # heightmap-frame cell -> flat network-output cell (K*o*o: outside)
        # weights of the two extreme pixel rows (columns) of every patch row (column) on its
        # first and second coarse row: (2 ends, G) each
        self._wy = _end_weights(_extremes(post.Ay, self.r0, self.r1), self.r0, self.r1)
        self._wx = _end_weights(_extremes(post.Ax, self.c0, self.c1), self.c0, self.c1)

    def patch_max(self, coarse: np.ndarray) -> np.ndarray:
        """``(2, k, Gr, Gc)`` for coarse maps ``(2, k, o, o)``: the largest upsampled Q over the
        heightmap pixels of every coarse patch (the largest of its four extreme pixels), all
        patches and all four extreme pixels in one array expression."""
        (ay, by), (ax, bx) = self._wy, self._wx
        top, bottom = coarse[:, :, self.r0, :], coarse[:, :, self.r1, :]  # (2, k, Gr, o)
        rows = ay[:, None, None, :, None] * top + by[:, None, None, :, None] * bottom  # (2 ends, 2, k, Gr, o)
        left, right = rows[..., self.c0], rows[..., self.c1]  # (2 ends, 2, k, Gr, Gc)
        q = ax[:, None, None, None, None, :] * left + bx[:, None, None, None, None, :] * right
        return q.max(axis=(0, 1))  # (2 column ends, 2 row ends, 2, k, Gr, Gc) -> (2, k, Gr, Gc)

    def needed(self, coarse: np.ndarray, threshold: float, rotations: np.ndarray) -> np.ndarray:
        """``(K, o, o)`` network-output cells to re-score: the corners of every patch, in
        ``rotations``, with a heightmap pixel whose Q is at least ``threshold`` (either primitive).
        The test allows for float32 rounding (the patch maxima are summed in another order than
        :meth:`Postprocessor.full_q`), so it never drops a pixel within the bound."""
        slack = 8 * float(np.finfo(np.float32).eps) * max(1.0, float(np.abs(coarse).max(initial=0.0)))
        keep = np.zeros(self.K, dtype=bool)
        keep[np.asarray(rotations, dtype=np.intp)] = True
        sel = np.flatnonzero(keep)  # only these rotations' patches are tested
        hit = (self.patch_max(coarse[:, sel]) >= threshold - slack).any(axis=0)  # (k, Gr, Gc)
        # heightmap frame: rows^T @ hit @ cols as two plain products (einsum's naive loop: ~1 ms)
        cells = (self._rows_t @ hit.astype(np.float32) @ self._cols) > 0  # (k, o, o)
        src = self.gather.reshape(self.K, self.o * self.o)[sel]  # their cells' network-output cells
        flat = np.zeros(self.K * self.o * self.o + 1, dtype=bool)
        flat[src[cells.reshape(len(sel), -1)]] = True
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


CellsInfer = Callable[[np.ndarray], np.ndarray]  # (n, 3) windows -> (n, 2, m, m)
RotationsInfer = Callable[[np.ndarray], np.ndarray]  # rotation indices -> (k, 2, o, o)


@dataclass(frozen=True)
class StepInput:
    """One step's INT8 output ``net_int8`` ``(K, 2, o, o)``, its heightmap ``depth`` (for the
    action's position) and the previous action (the second-best rule's exclusion)."""

    net_int8: np.ndarray
    depth: np.ndarray
    previous: Optional[Action] = None


@dataclass(frozen=True)
class FloatSide:
    """What the float twin can re-score: whole rotations (``rotations``), and in the cells mode
    cell blocks (``cells``, through the cells graph of ``block`` x ``block`` cells, each costing
    ``block_cost`` rotations) chosen by ``rule``."""

    rotations: RotationsInfer
    cells: Optional[CellsInfer] = None
    rule: Optional[CellRule] = None
    block: int = 0
    block_cost: float = 1.0


def select_rotations(scores: np.ndarray, mode: Mode) -> np.ndarray:
    """Rotation indices the rotations ``mode`` re-scores, best INT8 score first (ties: lower
    index first): the ``k`` best, or (adaptive) those within ``bound`` of the best, at most ``k``."""
    order = np.argsort(-scores, kind="stable")
    if not mode.adaptive:
        return order[: min(mode.k, len(order))]
    keep = scores[order] >= scores[order[0]] - float(mode.bound)  # type: ignore[arg-type]
    return order[: max(1, min(int(keep.sum()), mode.k))]


def _float_q(q: Any, shape: Tuple[int, ...], what: str) -> np.ndarray:
    """The float side's output as float32, checked to have ``shape`` and finite values."""
    q = np.asarray(q, dtype=np.float32)
    if q.shape != shape:
        raise EdgeqError(f"{what} returned shape {q.shape}; expected {shape}")
    if not np.isfinite(q).all():
        raise EdgeqError(
            f"{what} returned {int(q.size - np.isfinite(q).sum())} non-finite Q value(s) (NaN/inf)"
        )
    return q


def refined_step(
    post: Postprocessor, mode: Mode, step: StepInput, float_side: FloatSide
) -> Tuple[Action, np.ndarray, StepRecord]:
    """One refined decision (module docstring) in a cells or rotations ``mode``: the action, the
    coarse maps it was made on (float where re-scored, INT8 elsewhere) and a :class:`StepRecord`."""
    net_int8, fs = step.net_int8, float_side
    coarse8 = post.unrotate(net_int8)
    exclude = step.previous.key() if step.previous is not None else None
    scores = rotation_scores(post, coarse8)
    K = post.K
    if mode.kind == "rotations":
        sel = select_rotations(scores, mode)
        windows = np.zeros((0, 3), dtype=np.intp)
        whole = [int(r) for r in sel]
        threshold = None
    elif mode.kind == "cells":
        if fs.rule is None or fs.cells is None:
            raise EdgeqError("the cells mode needs the cells graph of the float twin")
        _, best8 = post.best(coarse8, exclude)
        threshold = best8 - float(mode.bound)  # type: ignore[arg-type]
        order = np.argsort(-scores, kind="stable")[: max(1, min(mode.cap, K))]
        needed = fs.rule.needed(coarse8, threshold, order)
        windows, whole = plan_windows(needed, fs.block, fs.block_cost)
    else:
        raise EdgeqError(f"refined_step needs a cells or rotations mode, not {mode.kind}")
    t0 = time.perf_counter()
    mixed = np.array(net_int8, dtype=np.float32, copy=True)
    exact = np.zeros((K, post.o, post.o), dtype=bool)
    if len(windows):
        b = fs.block
        q = _float_q(fs.cells(windows), (len(windows), net_int8.shape[1], b, b), "cells graph")  # type: ignore[misc]
        for (k, i0, j0), blk in zip(windows, q):
            mixed[k, :, i0 : i0 + b, j0 : j0 + b] = blk
            exact[k, i0 : i0 + b, j0 : j0 + b] = True
    if whole:
        sel_whole = np.asarray(whole, dtype=np.intp)
        mixed[sel_whole] = _float_q(fs.rotations(sel_whole), (len(whole),) + net_int8.shape[1:], "float twin")
        exact[sel_whole] = True
    seconds = time.perf_counter() - t0
    coarse = post.unrotate(mixed)
    touched = sorted({int(k) for k in windows[:, 0]} | set(whole), key=lambda r: (-scores[r], r))
    if mode.kind == "rotations":
        key, qv = post.best(coarse, exclude, rotations=np.asarray(whole, dtype=np.intp))
    else:
        ex = fs.rule.exact_in_heightmap(exact)  # type: ignore[union-attr]
        masked = np.where(ex[None], coarse, UNSCORED).astype(np.float32)
        key, qv = post.best(masked, exclude)
    record = StepRecord(
        tuple(touched),
        int(len(windows)),
        len(whole),
        float(len(windows) * fs.block_cost + len(whole)),  # rotation-equivalents
        float(seconds),
        threshold,
    )
    return post.action(key, qv, step.depth), coarse, record


# -- the rules' bound and cap, from held-out policy states ----------------------------------------
def rotation_scores(post: Postprocessor, coarse: np.ndarray) -> np.ndarray:
    """``(K,)``: each rotation's best Q over both primitives and every heightmap pixel (exact: the
    bilinear interpolant's maximum lies on the candidate rows and columns :meth:`Postprocessor.best`
    also evaluates)."""
    return post.candidates(coarse).max(axis=(0, 2, 3))


def gap_and_rank(post: Postprocessor, coarse_int8: np.ndarray, float_rotation: int) -> Tuple[float, int]:
    """What the rotation rule must cover for one state: how far below the INT8 best the float
    model's best rotation scores in INT8 (>= 0), and its rank (how many rotations INT8 scores
    strictly higher; 0 = its best)."""
    s = rotation_scores(post, coarse_int8)
    mine = s[int(float_rotation)]
    return float(s.max() - mine), int((s > mine).sum())


#: The coverage an INT8 file's bounds are fitted at unless ``--refine-coverage`` says otherwise:
#: a new state's float decision is re-scored with probability >= 0.995 (the fidelity target of
#: 99.5 % top-1 agreement; with the default 200 held-out states, the largest pixel gap).
DEFAULT_COVERAGE = 0.995


def conformal_index(n: int, coverage: float) -> int:
    """0-based index into ``n`` sorted held-out values of the split-conformal quantile: a new,
    exchangeable state's value is at most that one with probability >= ``coverage`` (the
    ``ceil((n + 1) * coverage)``-th smallest; the largest when ``n`` is too small for that)."""
    if not (isinstance(coverage, float) and 0.0 < coverage < 1.0):
        raise EdgeqError(
            f"refine coverage {coverage!r} is not accepted; expected a fraction in (0, 1), e.g. 0.99"
        )
    return int(min(n, math.ceil((n + 1) * coverage))) - 1


def bound_from_gaps(gaps: Any, coverage: float = DEFAULT_COVERAGE) -> float:
    """The split-conformal quantile of the held-out states' gaps at ``coverage`` (with 200 states
    and 0.995, the largest gap): a new state's gap lies within it with probability >= ``coverage``."""
    g = np.sort(np.asarray(gaps, dtype=np.float64))
    if g.size == 0 or not np.isfinite(g).all() or (g < 0).any():
        raise EdgeqError("the adaptive bound needs at least one finite, non-negative rotation gap")
    return float(g[conformal_index(int(g.size), coverage)])


def cap_from_ranks(ranks: Any, num_rotations: int, coverage: float = DEFAULT_COVERAGE) -> int:
    """The most rotations a rule looks at: the conformal quantile (as :func:`bound_from_gaps`) of
    the INT8 rank of the float-best rotation on the held-out states, plus one (rank r needs r + 1
    rotations), at most K."""
    r = np.sort(np.asarray(ranks, dtype=np.int64))
    if r.size == 0 or (r < 0).any():
        raise EdgeqError("the adaptive cap needs at least one non-negative rotation rank")
    return int(min(num_rotations, int(r[conformal_index(int(r.size), coverage)]) + 1))


#: Rotations the cells rule looks at beyond the conformal rank quantile, and the factor on the pixel
#: gaps' conformal quantile that makes its bound: the figures behind both are in docs/design.md §6.5.
CELLS_CAP_MARGIN = 1
CELLS_BOUND_MARGIN = 1.5


def cells_rule(
    pixel_gaps: Any, ranks: Any, num_rotations: int, coverage: float = DEFAULT_COVERAGE
) -> Tuple[float, int]:
    """(bound, cap) of the cells rule from held-out states' pixel gaps and fp32-decision rotation
    ranks: the gaps' conformal quantile at ``coverage`` times :data:`CELLS_BOUND_MARGIN`, and the
    ranks' quantile plus one plus :data:`CELLS_CAP_MARGIN` rotations (at most K)."""
    bound = bound_from_gaps(pixel_gaps, coverage) * CELLS_BOUND_MARGIN
    cap = min(int(num_rotations), cap_from_ranks(ranks, num_rotations, coverage) + CELLS_CAP_MARGIN)
    return float(bound), int(cap)
