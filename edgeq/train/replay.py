"""Rank-based stochastic prioritized replay (VPG's experience replay, docs/design.md §4).

Every executed action stays in the memory as a :class:`Transition` (its heightmaps are on disk
in the run folder, so the memory holds only indices and numbers). To replay, the candidates are
sorted by |TD error| ascending and one is drawn at rank ``round(u * (n - 1))`` with ``u`` from
numpy's ``power(a)`` distribution (density ``a * u**(a-1)`` on [0, 1]): with VPG's ``a = 2`` a
transition's chance grows linearly with its rank, so surprising transitions come back most often
while every transition keeps a chance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ..errors import EdgeqError


@dataclass
class Transition:
    """One executed action of the log: state ``iteration``, action, reward, target and error."""

    iteration: int  # index of the state's heightmap in the run folder
    primitive: int  # 0 push, 1 grasp
    rotation: int
    row: int
    col: int
    reward: float
    done: bool  # the scene was empty after the action: no bootstrap from s'
    next_final: bool  # s' is the episode's final heightmap (data/final-heightmaps/), not iteration + 1
    label: float  # target y computed when the transition was last trained
    predicted: float  # Q(s, a) when the transition was last trained
    label_version: int  # target-network version ``label`` was computed with (-1: none)

    @property
    def td_error(self) -> float:
        return abs(self.label - self.predicted)


class RankReplay:
    """All past transitions, sampled by the rank of their |TD error|."""

    def __init__(self, power: float = 2.0) -> None:
        if not power > 0:
            raise EdgeqError(f"replay power {power!r} must be > 0")
        self.power = float(power)
        self.items: List[Transition] = []

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Transition:
        return self.items[i]

    def add(self, t: Transition) -> int:
        """Store a transition; returns its index."""
        self.items.append(t)
        return len(self.items) - 1

    def candidates(
        self, primitive: Optional[int] = None, other_than_reward: Optional[float] = None
    ) -> List[int]:
        """Indices of transitions with ``primitive`` whose reward differs from ``other_than_reward``."""
        return [
            i
            for i, t in enumerate(self.items)
            if (primitive is None or t.primitive == primitive)
            and (other_than_reward is None or t.reward != other_than_reward)
        ]

    def sample(self, rng: np.random.Generator, candidates: Optional[Sequence[int]] = None) -> Optional[int]:
        """Draw one index among ``candidates`` (default: all) by |TD| rank; None when empty."""
        idx = np.asarray(range(len(self.items)) if candidates is None else candidates, dtype=np.int64)
        if idx.size == 0:
            return None
        td = np.array([self.items[i].td_error for i in idx], dtype=np.float64)
        order = idx[np.argsort(td, kind="stable")]  # ascending surprise; ties keep age order
        rank = int(np.round(rng.power(self.power) * (idx.size - 1)))
        return int(order[rank])

    def update(self, i: int, label: float, predicted: float, label_version: int) -> None:
        """Record a transition's new target and prediction after it was trained again."""
        t = self.items[i]
        t.label, t.predicted, t.label_version = float(label), float(predicted), int(label_version)

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` transitions (resume after an interruption)."""
        del self.items[n:]

    # -- persistence: plain lists, loadable with torch.load(weights_only=True) ---------------
    def state_dict(self) -> Dict[str, Any]:
        cols: Dict[str, Any] = {f.name: [] for f in fields(Transition)}
        for t in self.items:
            for k, v in asdict(t).items():
                cols[k].append(v)
        return {"power": self.power, "columns": cols}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        cols = state["columns"]
        names = [f.name for f in fields(Transition)]
        missing = [n for n in names if n not in cols]
        if missing:
            raise EdgeqError(f"replay state lacks column(s) {missing}")
        n = len(cols[names[0]])
        self.power = float(state["power"])
        self.items = [Transition(**{k: cols[k][i] for k in names}) for i in range(n)]
