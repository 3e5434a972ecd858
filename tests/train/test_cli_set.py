"""`edgeq train --set FIELD=VALUE` and the shipped README's command: they round-trip."""

from __future__ import annotations

import shlex

import pytest

from edgeq.cli.train_cmds import _parse_settings
from edgeq.errors import EdgeqError
from edgeq.train import TrainConfig
from edgeq.train.ship import train_command


def test_ship_command_round_trips_through_set() -> None:
    cfg = TrainConfig(
        iterations=6000, target_network=False, replay_refresh_targets=False, push_reward=0.25, blocks="vpg"
    )
    words = shlex.split(train_command(cfg, "run"))
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    assert TrainConfig(iterations=6000, **_parse_settings(sets)) == cfg


@pytest.mark.parametrize(
    "item, message",
    [
        ("gama=0.9", "FIELD one of"),
        ("target_network=maybe", "true or false"),
        ("lr=fast", "takes a float"),
    ],
)
def test_bad_set_is_one_line(item: str, message: str) -> None:
    with pytest.raises(EdgeqError, match=message):
        _parse_settings([item])
