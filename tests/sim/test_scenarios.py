"""The 10 shipped test scenarios and the VPG test-case file format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.sim import SimEnv, format_scenario, list_scenarios, parse_scenario, scenario_dir

NAMES = list_scenarios()


def test_ten_scenarios_with_previews() -> None:
    assert len(NAMES) == 10
    for name in NAMES:
        assert (scenario_dir() / "png" / f"{name}.png").is_file(), name


@pytest.mark.parametrize("name", NAMES)
def test_scenario_loads_and_stays_in_the_workspace(name: str) -> None:
    sc = parse_scenario(name)
    assert len(sc.objects) >= 4
    with SimEnv(seed=0) as env:
        env.load_scenario(name)
        assert env.objects_outside_workspace() == []
        assert env.num_objects_in_workspace() == len(sc.objects)
        for obj, spec in zip(env.objects, sc.objects):  # settling moved nothing noticeably
            (x, y, _), _ = env.pose(obj.name)
            assert np.hypot(x - spec.position[0], y - spec.position[1]) < 0.003, obj.name
        # cluttered: every block has a neighbour within 5.2 cm (centroids; blocks touch)
        xy = np.array([env.pose(o.name)[0][:2] for o in env.objects])
        dist = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1)) + np.eye(len(xy))
        assert dist.min(axis=1).max() < 0.052


def test_jittered_load_is_seeded() -> None:
    with SimEnv() as env:
        env.load_scenario("tight-row", jitter_m=0.0005, jitter_rad=0.02, seed=1)
        a = env.heightmap()[1]
        env.load_scenario("tight-row", jitter_m=0.0005, jitter_rad=0.02, seed=1)
        assert np.array_equal(a, env.heightmap()[1])
        env.load_scenario("tight-row", jitter_m=0.0005, jitter_rad=0.02, seed=2)
        assert not np.array_equal(a, env.heightmap()[1])


def test_format_round_trip(tmp_path: Path) -> None:
    sc = parse_scenario("cross")
    path = tmp_path / "copy.txt"
    path.write_text(format_scenario(sc.objects))
    assert parse_scenario(path).objects == sc.objects


def test_unknown_scenario_name_lists_the_valid_ones() -> None:
    with pytest.raises(EdgeqError, match="unknown scenario 'tight-rwo'; did you mean 'tight-row'.*valid: "):
        parse_scenario("tight-rwo")
    with pytest.raises(EdgeqError, match="scenario file 'nope/x.txt' does not exist"):
        parse_scenario("nope/x.txt")


@pytest.mark.parametrize(
    "line, message",
    [
        ("cube 1 0 0 -0.5 0 0.015 0 0", r"bad.txt:3: expected 10 fields 'shape r g b x y z rx ry rz', got 9"),
        ("cubee 1 0 0 -0.5 0 0.015 0 0 0", r"bad.txt:3: unknown shape 'cubee'; did you mean 'cube'"),
        ("cube 1 0 x -0.5 0 0.015 0 0 0", r"bad.txt:3: r g b must be numbers, got '1 0 x'"),
        ("cube 2 0 0 -0.5 0 0.015 0 0 0", r"bad.txt:3: colour \(2.0, 0.0, 0.0\) out of range"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(f"# a comment\ncube 1 0 0 -0.5 0 0.015 0 0 0\n{line}\n")
    with pytest.raises(EdgeqError, match=message) as info:
        parse_scenario(path)
    assert "\n" not in str(info.value)


def test_empty_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "empty.txt"
    path.write_text("# nothing\n\n")
    with pytest.raises(EdgeqError, match="has no objects"):
        parse_scenario(path)
