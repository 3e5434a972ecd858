"""BenchOptions: the checked options object edgeq bench builds and run_bench takes whole."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from edgeq.bench.options import DEFAULT_REFINE_ROWS, BenchOptions
from edgeq.errors import EdgeqError


@pytest.mark.parametrize(
    "kw, message",
    [
        ({}, "give exactly one of model=PATH or arch=NAME"),
        ({"model": "m.onnx", "arch": "fcn-80-3l"}, "give exactly one of model=PATH or arch=NAME"),
        ({"arch": "a", "steps": 0}, "steps=0 is not accepted; expected an int >= 1"),
        ({"arch": "a", "per_round": True}, "per_round=True is not accepted; expected an int >= 1"),
        ({"arch": "a", "warmup": -1}, "warmup=-1 is not accepted; expected an int >= 0"),
        ({"arch": "a", "slow_s": -1.0}, "slow_s=-1.0 is not accepted"),
        ({"arch": "a", "load": 65}, "load 65 is not accepted; expected 0..64"),
        ({"arch": "a", "threads": 0}, "threads"),
        ({"arch": "a", "refine_rows": ("0", "nonsense")}, "nonsense"),
    ],
)
def test_check_names_the_bad_field_in_one_line(kw: dict, message: str) -> None:
    with pytest.raises(EdgeqError) as e:
        BenchOptions(**kw).check()
    assert message in str(e.value) and "\n" not in str(e.value)


def test_check_normalises_and_settings_are_the_fields() -> None:
    o = BenchOptions(arch="fcn-80-3l", refine_rows=("0, 4", "none"), load=None, cache="c").check()
    assert o.refine_rows == ("0", "4") and o.load == 0 and o.cache == Path("c")
    assert BenchOptions(arch="a").check().refine_rows == DEFAULT_REFINE_ROWS
    settings = o.settings()
    assert list(settings) == [f.name for f in dataclasses.fields(BenchOptions)]
    assert settings["cache"] == "c" and settings["refine_rows"] == ["0", "4"]
    assert settings["arch"] == "fcn-80-3l"
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.steps = 3  # type: ignore[misc]


def test_checked_options_check_again_the_same() -> None:
    for o in (BenchOptions(arch="a"), BenchOptions(model="m.onnx", refine_rows=("none",), load=2)):
        once = o.check()
        assert once.check() == once
