"""push_payoff on a hand-written run folder: counts worked out by hand."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from edgeq.errors import EdgeqError
from edgeq.train.pushes import push_payoff


def _log(run: Path, name: str, rows: list) -> None:
    (run / "transitions").mkdir(parents=True, exist_ok=True)
    (run / "transitions" / f"{name}.log.txt").write_text(
        "".join(" ".join(str(v) for v in r) + "\n" for r in rows)
    )


def test_push_payoff_by_hand(tmp_path: Path) -> None:
    # it: 0 push ok, 1 grasp ok (after a changing push), 2 push fail, 3 grasp fail (after a failed push),
    #     4 grasp ok; new scene after 4; 5 grasp ok (first of a scene: not counted), 6 push ok, 7 grasp fail.
    prims = [0, 1, 0, 1, 1, 1, 0, 1]
    rewards = [0.5, 1, 0, 0, 1, 1, 0.5, 0]
    exploit = [1, 1, 0, 1, 1, 0, 1, 1]
    _log(tmp_path, "executed-action", [[p, 0, 10, 10] for p in prims])
    _log(tmp_path, "reward-value", [[r] for r in rewards])
    _log(tmp_path, "is-exploit", [[e] for e in exploit])
    _log(tmp_path, "clearance", [[4]])
    p = push_payoff(tmp_path)
    assert (p.iterations, p.pushes) == (8, 3)
    assert math.isclose(p.push_changed, 2 / 3)
    assert p.greedy_actions == 6 and math.isclose(p.greedy_push_share, 2 / 6)
    assert p.grasps_after_changing_push == 2 and math.isclose(
        p.grasp_success_after_changing_push, 0.5
    )  # it 1, 7
    assert p.grasps_after_other == 2 and math.isclose(p.grasp_success_after_other, 0.5)  # it 3, 4
    assert "3 pushes" in p.text()
    with pytest.raises(EdgeqError, match=r"start=9 leaves no iterations: the run has 8"):
        push_payoff(tmp_path, start=9)
