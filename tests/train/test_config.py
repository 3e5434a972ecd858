"""TrainConfig: the paper's defaults, VPG's epsilon schedule by hand, one-line errors."""

from __future__ import annotations

import json

import pytest

from edgeq.errors import EdgeqError
from edgeq.train import TrainConfig


def test_paper_defaults_and_epsilon_schedule() -> None:
    c = TrainConfig()
    assert (c.gamma, c.lr, c.momentum, c.weight_decay) == (0.5, 1e-4, 0.9, 2e-5)
    assert (c.num_objects, c.grasp_reward, c.push_reward, c.reset_after_no_reward) == (10, 1.0, 0.5, 10)
    assert c.epsilon(0) == 0.5
    assert c.epsilon(1000) == pytest.approx(0.5 * 0.9998**1000)  # 0.4094
    assert c.epsilon(8047) == pytest.approx(0.1, abs=1e-4)  # 0.5 * 0.9998^t reaches 0.1 near t = 8047
    assert c.epsilon(20000) == 0.1


def test_json_round_trip_and_replace() -> None:
    c = TrainConfig(seed=7, iterations=10)
    assert TrainConfig.from_dict(json.loads(c.to_json())) == c
    assert c.replace(iterations=20).iterations == 20 and c.replace(iterations=20).seed == 7


def test_errors_name_the_bad_value() -> None:
    with pytest.raises(EdgeqError, match=r"gamma 1.5 \(valid: in \[0, 1\)\); lr -1 \(valid: > 0\)"):
        TrainConfig(gamma=1.5, lr=-1)
    with pytest.raises(EdgeqError, match="did you mean 'fcn-80-4l'"):
        TrainConfig(arch="fcn-80-4")
    with pytest.raises(EdgeqError, match=r"unknown training config field\(s\) \['gama'\]"):
        TrainConfig.from_dict({"gama": 0.5})
