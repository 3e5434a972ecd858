"""Do pushes pay off? Measured from a run folder's logs (VPG layout, docs/training.md).

For the iterations ``[start, end)``: how often the scene changed after a push (VPG's +0.5), and
the success of the grasp that follows a push that changed the scene, against grasps that follow
anything else (within the same scene); also how often the greedy (not explored) action was a
push. If pushes set up grasps, the first grasp success is the higher.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Union

import numpy as np

from ..errors import EdgeqError
from .logger import read_log


@dataclass(frozen=True)
class PushPayoff:
    iterations: int
    pushes: int
    push_changed: float  # share of pushes that changed the heightmap (rewarded)
    greedy_actions: int
    greedy_push_share: float  # pushes among the greedy (exploit) actions
    grasps_after_changing_push: int
    grasp_success_after_changing_push: float
    grasps_after_other: int
    grasp_success_after_other: float

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    def text(self) -> str:
        pct = lambda v: "-" if np.isnan(v) else f"{100 * v:.1f} %"  # noqa: E731
        return (
            f"{self.iterations} iterations: {self.pushes} pushes, {pct(self.push_changed)} changed the "
            f"scene; greedy actions that pushed {pct(self.greedy_push_share)} of {self.greedy_actions}; "
            f"grasp success after a changing push {pct(self.grasp_success_after_changing_push)} "
            f"(n={self.grasps_after_changing_push}) vs after anything else "
            f"{pct(self.grasp_success_after_other)} (n={self.grasps_after_other})"
        )


def _rate(x: np.ndarray) -> float:
    return float(x.mean()) if x.size else float("nan")


def push_payoff(run_dir: Union[str, Path], start: int = 0, end: Optional[int] = None) -> PushPayoff:
    """Push statistics of iterations ``start .. end`` of a run folder."""
    acts = read_log(run_dir, "executed-action")
    if acts.size == 0:
        raise EdgeqError(f"'{run_dir}' has no executed actions yet")
    prim = acts[:, 0].astype(int)
    reward = read_log(run_dir, "reward-value")[:, 0]
    exploit = read_log(run_dir, "is-exploit")[:, 0].astype(bool)
    cleared = read_log(run_dir, "clearance")
    n = min(len(prim), len(reward), len(exploit))
    prim, reward, exploit = prim[:n], reward[:n], exploit[:n]
    new_scene = np.zeros(n, dtype=bool)  # iteration i begins a new scene
    new_scene[0] = True
    for it in cleared.reshape(-1).astype(int):
        if it + 1 < n:
            new_scene[it + 1] = True
    end = n if end is None else min(end, n)
    if start < 0 or start >= end:
        raise EdgeqError(
            f"start={start} leaves no iterations: the run has {n} (valid: 0 <= start < end <= {n})",
            params=("start", "end"),
        )
    idx = np.arange(max(start, 1), end)
    grasp = idx[prim[idx] == 1]
    grasp = grasp[~new_scene[grasp]]
    after_push = (prim[grasp - 1] == 0) & (reward[grasp - 1] > 0)
    ok = reward[grasp] > 0
    window = np.arange(start, end)
    pushes = window[prim[window] == 0]
    greedy = window[exploit[window]]
    return PushPayoff(
        iterations=int(end - start),
        pushes=int(pushes.size),
        push_changed=_rate(reward[pushes] > 0),
        greedy_actions=int(greedy.size),
        greedy_push_share=_rate(prim[greedy] == 0),
        grasps_after_changing_push=int(after_push.sum()),
        grasp_success_after_changing_push=_rate(ok[after_push]),
        grasps_after_other=int((~after_push).sum()),
        grasp_success_after_other=_rate(ok[~after_push]),
    )
