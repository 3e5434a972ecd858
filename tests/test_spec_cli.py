"""Model spec serialisation and the `edgeq info` command."""

from __future__ import annotations

import json

import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.spec import ModelSpec, pad_size


def test_spec_defaults_are_vpg_values() -> None:
    s = ModelSpec()
    assert s.heightmap_size == (224, 224) and s.resolution == 0.002 and s.num_rotations == 16
    assert s.workspace == ((-0.724, -0.276), (-0.224, 0.224), (-0.0001, 0.4))
    assert s.color_mean == (0.485, 0.456, 0.406) and s.color_std == (0.229, 0.224, 0.225)
    assert (s.depth_mean, s.depth_std) == (0.01, 0.03)
    assert s.pad_size == 320 and pad_size(448, 448) == 640
    assert s.rotation_angles_deg[1] == 22.5


def test_spec_round_trip_and_errors() -> None:
    s = ModelSpec(arch="fcn-80-3l", input_size=80, extra={"trained_iterations": 10})
    assert ModelSpec.from_json(s.to_json()) == s
    assert json.loads(s.to_json())["format"] == 1
    with pytest.raises(EdgeqError, match="unknown model spec field"):
        ModelSpec.from_dict({"arch": "x", "colour": 1})
    with pytest.raises(EdgeqError, match="num_rotations 0"):
        ModelSpec(num_rotations=0)
    with pytest.raises(EdgeqError, match="not valid JSON"):
        ModelSpec.from_json("{")


def test_info_all_reproduces_table1(run_cli) -> None:
    code, out, err = run_cli(["info", "--all"])
    assert code == 0, err
    for figure in (
        "3,493,276,384",
        "872,655,520",
        "616,655,392",
        "92,615,869,440",
        "32,186,144",
        "28,086,144",
        "872.66M",
        "13.96",
    ):
        assert figure in out, figure


def test_info_one_model(run_cli) -> None:
    code, out, _ = run_cli(["info", "fcn-160-4l"])
    assert code == 0
    assert "872,655,520" in out and "13,962,488,320" in out and "160 x 160" in out
    code, out, _ = run_cli(["info", "vpg"])
    assert "32.19M" in out and "28.09M" in out and "92.62G" in out


def test_info_unknown_model(run_cli) -> None:
    code, out, err = run_cli(["info", "fcn-160-4k"])
    assert code == 2 and out == ""
    assert err.strip().splitlines() == [err.strip()] and "did you mean 'fcn-160-4l'" in err


def test_usage_errors_are_one_line_exit_2(run_cli) -> None:
    """Typer/click usage errors (unknown option, missing argument) get the same one-line treatment."""
    for args in (["info", "--bogus"], ["export"], ["no-such-command"]):
        code, out, err = run_cli(args)
        assert code == 2, (args, err)
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, (args, err)
        assert "Traceback" not in err
