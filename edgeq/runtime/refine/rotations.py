"""Whole-rotation re-scoring (the ``rotations`` modes): which rotations the float twin re-runs.

An INT8 network's Q error is about as large as the margins between distinct graspable objects,
so its argmax often lands on another object at another rotation (docs/design.md §6.3). The
rotations are few (K = 16) and the error is largely shared across them, so the INT8 maps rank
rotations well even where their argmax is wrong. A refined step therefore

1. runs the INT8 network on all K rotations (one batched call), as a plain step does;
2. scores each rotation by its INT8 best, ``s_r = max over primitives and heightmap pixels``;
3. picks the rotations worth a second look: the ``k`` best (``fixed``), or every rotation whose
   ``s_r`` is within ``bound`` of the best (``adaptive``; ``bound`` is measured by ``edgeq
   calibrate`` on held-out policy states and stored in the INT8 file);
4. runs the float twin (the fp32 model the INT8 file was made from) on those rotations only, one
   batched call of ``k`` rotations;
5. decides by argmax over the float maps of those rotations, the second-best rule included.

The decision equals the float model's own whenever the float model's best rotation is among the
re-scored ones. Cost: the INT8 pass plus ``k / K`` of a float pass (a twin that takes only the
whole K batch, a fixed-batch engine, runs all K: a whole float pass). Torch-free, Python 3.8.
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

MODES = ("off", "fixed", "adaptive")
#: ``Runtime(refine=...)`` words; an int k >= 1 means fixed k, 0 means off.
WORDS = ("auto", "adaptive", "off")


@dataclass(frozen=True)
class RefinePolicy:
    """How many rotations the float twin re-scores.

    ``mode``: ``off`` (plain INT8), ``fixed`` (the ``k`` best rotations by INT8 score) or
    ``adaptive`` (every rotation within ``bound`` Q units of the INT8 best, at most ``k``).
    """

    mode: str
    k: int = 0
    bound: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise EdgeqError(f"refine mode '{self.mode}' is not accepted; valid: {', '.join(MODES)}")
        if self.mode != "off" and (isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1):
            raise EdgeqError(
                f"refine k {self.k!r} is not accepted; expected a whole number of rotations >= 1"
            )
        if self.mode == "adaptive" and not (math.isfinite(self.bound) and self.bound >= 0):
            raise EdgeqError(
                f"refine bound {self.bound!r} is not accepted; expected a finite Q difference >= 0"
            )

    @property
    def active(self) -> bool:
        return self.mode != "off"

    def describe(self) -> str:
        if self.mode == "off":
            return "plain INT8"
        if self.mode == "fixed":
            return f"refined: float twin re-scores the {self.k} best rotations"
        return (
            f"refined (adaptive): float twin re-scores rotations within {self.bound:.4g} of the "
            f"INT8 best (at most {self.k})"
        )


def parse_refine(value: Any, num_rotations: int) -> Tuple[str, int]:
    """``Runtime(refine=...)`` -> (word, k): ``auto`` / ``adaptive`` / ``off`` or fixed ``k``.

    Accepted: ``"auto"`` (default: adaptive when the INT8 file names a float twin), ``"adaptive"``,
    ``0`` / ``"0"`` / ``"off"`` (plain INT8), or a whole number ``1 .. K`` (fixed k)."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in WORDS:
            return text, 0
        if text.isdigit():
            value = int(text)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= num_rotations:
        raise EdgeqError(
            f"refine {value!r} is not accepted; expected auto, adaptive, off, or a number of "
            f"rotations 0 .. {num_rotations}"
        )
    return ("off", 0) if value == 0 else ("fixed", int(value))


def rotation_scores(post: Postprocessor, coarse: np.ndarray) -> np.ndarray:
    """``(K,)``: each rotation's best Q over both primitives and every heightmap pixel.

    Exact for the upsampled maps: the bilinear interpolant's maximum lies on the candidate rows
    and columns that :meth:`Postprocessor.best` also evaluates."""
    cand = post.candidates(coarse)  # (2, K, nr, nc)
    return cand.max(axis=(0, 2, 3))


def select_rotations(scores: np.ndarray, policy: RefinePolicy) -> np.ndarray:
    """Rotation indices to re-score, best INT8 score first (ties: lower index first)."""
    order = np.argsort(-scores, kind="stable")
    if policy.mode == "fixed":
        return order[: min(policy.k, len(order))]
    if policy.mode == "adaptive":
        keep = scores[order] >= scores[order[0]] - policy.bound
        return order[: max(1, min(int(keep.sum()), policy.k))]
    raise EdgeqError("select_rotations needs a fixed or adaptive policy")


def rotation_gap(post: Postprocessor, coarse_int8: np.ndarray, float_rotation: int) -> float:
    """How far below the INT8 best the float model's best rotation scores in INT8 (>= 0).

    What the adaptive bound must cover: a state whose gap exceeds the bound has its float-best
    rotation skipped."""
    return gap_and_rank(post, coarse_int8, float_rotation)[0]


def gap_and_rank(post: Postprocessor, coarse_int8: np.ndarray, float_rotation: int) -> Tuple[float, int]:
    """(gap, rank) of the float model's best rotation among the INT8 scores: the gap as in
    :func:`rotation_gap`; the rank = how many rotations INT8 scores strictly higher (0 = its best)."""
    s = rotation_scores(post, coarse_int8)
    mine = s[int(float_rotation)]
    return float(s.max() - mine), int((s > mine).sum())


#: The coverage an INT8 file's bounds are fitted at unless ``--refine-coverage`` says otherwise:
#: a new state's float decision is re-scored with probability >= 0.995 (the fidelity target of
#: 99.5 % top-1 agreement; with the default 200 held-out states, the largest pixel gap).
DEFAULT_COVERAGE = 0.995


def cap_from_ranks(ranks: Any, num_rotations: int, coverage: float = DEFAULT_COVERAGE) -> int:
    """The adaptive mode's largest number of rotations: the split-conformal quantile (as
    :func:`bound_from_gaps`) of the INT8 rank of the float-best rotation on the held-out states,
    plus one (rank r needs r + 1 rotations), at most K.

    The gap is heavy-tailed (one state with a large INT8 error sets a bound under which every
    state re-scores many rotations); the rank of the float-best rotation stays small."""
    r = np.sort(np.asarray(ranks, dtype=np.int64))
    if r.size == 0 or (r < 0).any():
        raise EdgeqError("the adaptive cap needs at least one non-negative rotation rank")
    return int(min(num_rotations, int(r[conformal_index(int(r.size), coverage)]) + 1))


@dataclass(frozen=True)
class Refined:
    """What the re-scoring stage did in one step."""

    rotations: Tuple[int, ...]  # re-scored, best INT8 score first
    scores: Tuple[float, ...]  # INT8 score of every rotation (index = rotation)
    float_seconds: float


def refined_decision(
    post: Postprocessor,
    batch: np.ndarray,
    net_int8: np.ndarray,
    float_infer: Callable[[np.ndarray], np.ndarray],
    policy: RefinePolicy,
    depth: np.ndarray,
    previous: Optional[Action] = None,
    pad_to_full: bool = False,
) -> Tuple[Action, np.ndarray, Refined]:
    """One refined decision (see the module docstring).

    ``batch``: the ``(K, 4, R, R)`` rotated inputs the INT8 network saw; ``net_int8`` its
    ``(K, 2, o, o)`` output; ``float_infer``: the float twin on ``(k, 4, R, R)`` -> ``(k, 2, o, o)``
    (``pad_to_full``: it takes the whole K batch only, as a fixed-batch engine does). Returns the
    action, the coarse maps it was made on ``(2, K, o, o)`` (float where re-scored, INT8
    elsewhere) and a :class:`Refined` record.
    """
    coarse_int8 = post.unrotate(net_int8)
    scores = rotation_scores(post, coarse_int8)
    sel = select_rotations(scores, policy)
    t0 = time.perf_counter()
    if pad_to_full:
        out = np.asarray(float_infer(batch))[sel]
    else:
        out = np.asarray(float_infer(np.ascontiguousarray(batch[sel])))
    seconds = time.perf_counter() - t0
    if out.shape != (len(sel),) + net_int8.shape[1:]:
        raise EdgeqError(
            f"float twin returned shape {out.shape}; expected {(len(sel),) + net_int8.shape[1:]}"
        )
    if not np.isfinite(out).all():
        raise EdgeqError(
            f"float twin returned {int(out.size - np.isfinite(out).sum())} non-finite Q value(s) (NaN/inf)"
        )
    mixed = np.array(net_int8, dtype=np.float32, copy=True)
    mixed[sel] = out
    coarse = post.unrotate(mixed)
    exclude = previous.key() if previous is not None else None
    key, q = post.best(coarse, exclude, rotations=sel)
    record = Refined(tuple(int(r) for r in sel), tuple(float(v) for v in scores), float(seconds))
    return post.action(key, q, depth), coarse, record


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
    """The adaptive bound stored in an INT8 file: the split-conformal quantile of the held-out
    states' rotation gaps at ``coverage`` (with 200 states and 0.995, the largest gap), so the
    float-best rotation of a new state lies within it with probability >= ``coverage``.
    docs/quantization.md has the measured trade-off between coverage and rotations re-scored."""
    g = np.sort(np.asarray(gaps, dtype=np.float64))
    if g.size == 0 or not np.isfinite(g).all() or (g < 0).any():
        raise EdgeqError("the adaptive bound needs at least one finite, non-negative rotation gap")
    return float(g[conformal_index(int(g.size), coverage)])


#: Rotations the cells rule looks at beyond the held-out states' conformal rank quantile. The rank
#: is discrete and its tail thin: on 200 fit states (largest rank 3) the 0.99 quantile gave a cap of
#: 4, and 1 % of 300 states from other scenes had their fp32 decision at rank 4 (top-1 98.0 %); one
#: more rotation gave 99.3 % for 0.06 rotation-equivalents more float work (docs/quantization.md).
CELLS_CAP_MARGIN = 1

#: The cells bound is the pixel gaps' conformal quantile times this. The quantile of one draw of
#: held-out states is itself random (with 200 states at 0.995 it is their largest gap: the realised
#: coverage is Beta(200, 1), below 0.99 one draw in eight). On the shipped FCN (700 policy states,
#: 400 scene-grouped re-draws of 200 fit / 300 judged) the margin raised the share of draws whose
#: 300 judged states reach 99.5 % top-1 from 0.62 to 0.85 (uint8) and from 0.67 to 0.91 (int8-sym),
#: for 0.16-0.27 rotation-equivalents more float work (docs/quantization.md).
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


__all__ = [
    "CELLS_BOUND_MARGIN",
    "CELLS_CAP_MARGIN",
    "DEFAULT_COVERAGE",
    "MODES",
    "RefinePolicy",
    "Refined",
    "bound_from_gaps",
    "cap_from_ranks",
    "cells_rule",
    "conformal_index",
    "gap_and_rank",
    "parse_refine",
    "refined_decision",
    "rotation_gap",
    "rotation_scores",
    "select_rotations",
]
