"""Decision equality with margins: the one helper every decision-comparing test goes through.

Two paths that compute the same Q maps with different arithmetic (another library's fp32
rounding, INT8 against fp32, a heightmap rebuilt from a camera frame) agree on the argmax only
where the reference decision wins by more than what the arithmetic can move. Each path's Q can
be off by ``error`` at every pixel, so the best and a rival can swap when their reference gap is
at most ``2 * error``. The helper asserts that gap first, and only then the equal decision; where
a scene is tied the test either makes the scene tie-free or asserts membership in the tied-best
set (:func:`assert_in_best_set`).

``q`` is the reference's full Q, shape ``(2, K, H, W)`` (push, grasp), and a decision is its key
``(primitive, rotation, row, col)`` (``Action.key()``).
"""

from __future__ import annotations

from typing import Iterable, Optional, Sequence, Tuple

import numpy as np

Key = Tuple[int, int, int, int]


def best_key(q: np.ndarray, exclude: Iterable[Sequence[int]] = ()) -> Key:
    """The reference argmax of ``q``, skipping the keys in ``exclude`` (VPG's second-best rule)."""
    flat = np.asarray(q, dtype=np.float64).copy()
    for key in exclude:
        flat[tuple(int(v) for v in key)] = -np.inf
    return tuple(int(v) for v in np.unravel_index(int(np.argmax(flat)), flat.shape))  # type: ignore[return-value]


def margin(q: np.ndarray, exclude: Iterable[Sequence[int]] = ()) -> float:
    """Best Q minus the best Q of any other action (the excluded keys do not compete)."""
    values = np.asarray(q, dtype=np.float64).copy()
    for key in exclude:
        values[tuple(int(v) for v in key)] = -np.inf
    flat = values.ravel()
    top = int(np.argmax(flat))
    best = float(flat[top])
    flat[top] = -np.inf
    return best - float(np.max(flat))


def assert_margin(q: np.ndarray, error: float, exclude: Iterable[Sequence[int]] = ()) -> None:
    """Fail unless the reference decision wins by more than ``2 * error`` (a tied scene is refused)."""
    if not np.isfinite(error) or error < 0:
        raise ValueError(f"error bound {error!r} must be finite and >= 0")
    exclude = list(exclude)
    gap = margin(q, exclude)
    assert gap > 2.0 * error, (
        f"the reference decision {best_key(q, exclude)} wins by {gap:.3g}, not more than twice the "
        f"arithmetic's error {error:.3g}: make the scene tie-free or use assert_in_best_set"
    )


def assert_same_decision(
    got: Sequence[int],
    q: np.ndarray,
    error: float,
    previous: Optional[Sequence[int]] = None,
) -> None:
    """``got`` equals the reference decision, which must win by more than ``2 * error``.

    ``previous``: the key the runtime was told was executed last; where the reference best repeats
    it, the reference decision is the second best and its margin is taken among the rest.
    """
    exclude = []
    if previous is not None and best_key(q) == tuple(int(v) for v in previous):
        exclude = [previous]
    assert_margin(q, error, exclude)
    want = best_key(q, exclude)
    assert tuple(int(v) for v in got) == want, (
        f"decided {tuple(got)}, the reference {want} (margin {margin(q, exclude):.3g} > 2 x {error:.3g})"
    )


def assert_in_best_set(got: Sequence[int], q: np.ndarray, error: float) -> None:
    """``got`` is one of the actions within ``2 * error`` of the reference best (a tie may go either way)."""
    if not np.isfinite(error) or error < 0:
        raise ValueError(f"error bound {error!r} must be finite and >= 0")
    values = np.asarray(q, dtype=np.float64)
    key = tuple(int(v) for v in got)
    best = float(values.max())
    assert values[key] >= best - 2.0 * error, (
        f"decided {key} at Q {values[key]:.6g}, more than 2 x {error:.3g} below the best {best:.6g} "
        f"at {best_key(values)}"
    )


def assert_same_or_tied(got: Sequence[int], q: np.ndarray, error: float) -> bool:
    """For states the test cannot choose (a trained policy's, a random net's): where the reference
    decision wins by more than ``2 * error``, ``got`` must equal it; otherwise it must be one of the
    tied-best actions. Returns whether the margin decided (so a test can require that most did)."""
    if margin(q) > 2.0 * error:
        assert_same_decision(got, q, error)
        return True
    assert_in_best_set(got, q, error)
    return False


def tied_best(q: np.ndarray, error: float) -> Sequence[Key]:
    """Every action within ``2 * error`` of the reference best, best first."""
    values = np.asarray(q, dtype=np.float64)
    best = float(values.max())
    idx = np.argwhere(values >= best - 2.0 * error)
    order = np.argsort(-values[tuple(idx.T)], kind="stable")
    return [tuple(int(v) for v in idx[i]) for i in order]  # type: ignore[misc]
