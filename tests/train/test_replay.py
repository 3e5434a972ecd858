"""Rank-based prioritized replay: high-|TD| transitions come back more often (fixed seed)."""

from __future__ import annotations

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.train.replay import RankReplay, Transition


def make(i: int, td: float, primitive: int = 1, reward: float = 0.0) -> Transition:
    return Transition(i, primitive, 0, 0, 0, reward, False, False, label=td, predicted=0.0, label_version=0)


def test_rank_sampling_follows_power_law_of_rank() -> None:
    n, draws = 100, 12000
    replay = RankReplay(power=2.0)
    order = np.random.default_rng(1).permutation(n)  # |TD| unrelated to insertion order
    for i in range(n):
        replay.add(make(i, float(order[i])))
    rng = np.random.default_rng(0)
    counts = np.bincount([replay.sample(rng) for _ in range(draws)], minlength=n)
    by_rank = counts[np.argsort(order)]  # by_rank[r]: draws of the transition with rank r
    # Reference: rank = round(U * (n-1)), P(U <= u) = u**2, so P(rank = r) = F(r+.5) - F(r-.5).
    edges = np.clip((np.arange(n + 1) - 0.5) / (n - 1), 0, 1)
    expected = np.diff(edges**2) * draws
    quart = by_rank.reshape(4, 25).sum(axis=1)
    assert quart[3] > 5 * quart[0]  # top quarter of |TD| drawn far more than the bottom quarter
    assert np.all(np.diff(quart) > 0)
    np.testing.assert_allclose(quart, expected.reshape(4, 25).sum(axis=1), rtol=0.07)
    assert counts.max() < 0.05 * draws  # stochastic: the most surprising is not always the one


def test_candidates_and_balance_filter() -> None:
    replay = RankReplay()
    replay.add(make(0, 1.0, primitive=1, reward=1.0))
    replay.add(make(1, 2.0, primitive=1, reward=0.0))
    replay.add(make(2, 3.0, primitive=0, reward=0.5))
    assert replay.candidates(1, 0.0) == [0]  # grasps that did not get reward 0
    assert replay.candidates(0, 0.5) == []
    assert replay.sample(np.random.default_rng(0), []) is None
    assert replay.sample(np.random.default_rng(0), [2]) == 2


def test_update_priority_and_state_round_trip() -> None:
    replay = RankReplay(power=3.0)
    for i in range(5):
        replay.add(make(i, 0.1 * i))
    replay.update(0, label=10.0, predicted=0.0, label_version=4)
    assert replay[0].td_error == 10.0 and replay[0].label_version == 4
    copy = RankReplay()
    copy.load_state_dict(replay.state_dict())
    assert copy.power == 3.0 and copy.items == replay.items
    copy.truncate(2)
    assert len(copy) == 2 and len(replay) == 5


def test_bad_power_is_refused() -> None:
    with pytest.raises(EdgeqError, match="power"):
        RankReplay(power=0)
