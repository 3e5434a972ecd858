"""Run-folder logs: hand-checked success rates, truncation on resume, the plot and the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.train import RunLogger, read_log, success_rates
from edgeq.train.logger import IterationRow, quantize_depth, read_heightmap, write_heightmap
from edgeq.train.plot import plot_run

# (primitive, reward) of 6 iterations: grasp ok, push no change, grasp fail, push ok, grasp ok, grasp fail
HISTORY = [(1, 1.0), (0, 0.0), (1, 0.0), (0, 0.5), (1, 1.0), (1, 0.0)]


def fake_run(tmp_path: Path) -> Path:
    log = RunLogger(tmp_path / "run")
    for i, (p, r) in enumerate(HISTORY):
        row = IterationRow((p, i % 16, 10 + i, 20 + i), r, r + 0.1, 0.2, exploit=i % 2 == 0, success=r > 0)
        log.log_iteration(i, row)
    log.log_clearance(4)
    return log.dir


def test_success_rates_by_hand(tmp_path: Path) -> None:
    rates = success_rates(fake_run(tmp_path), window=3)
    # window (t-3, t]: t=3 -> it 0..2: grasps ok,fail -> 1/2; pushes 0/1
    assert rates["grasp"][2] == pytest.approx(0.5) and rates["push"][2] == 0.0
    # t=6 -> it 3..5: grasps ok, fail -> 1/2; push ok -> 1
    assert rates["grasp"][5] == pytest.approx(0.5) and rates["push"][5] == 1.0
    assert np.isnan(rates["push"][0])  # no push yet
    assert rates["grasp_share"][5] == pytest.approx(2 / 3)
    assert list(rates["iteration"]) == [1, 2, 3, 4, 5, 6]


def test_log_rows_and_truncate(tmp_path: Path) -> None:
    run = fake_run(tmp_path)
    assert read_log(run, "executed-action")[3].tolist() == [0, 3, 13, 23]
    assert read_log(run, "grasp-success").tolist() == [[0, 1], [2, 0], [4, 1], [5, 0]]
    RunLogger(run).truncate(3)
    assert read_log(run, "executed-action").shape == (3, 4)
    assert read_log(run, "grasp-success").tolist() == [[0, 1], [2, 0]]
    assert read_log(run, "clearance").shape == (0, 1)
    with pytest.raises(EdgeqError, match="fewer than"):
        RunLogger(run).truncate(5)


def test_heightmap_round_trip_is_quantised_depth(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    depth = rng.uniform(0, 0.3, (224, 224)).astype(np.float32)
    write_heightmap(tmp_path / "c.png", tmp_path / "d.png", color, depth)
    c2, d2 = read_heightmap(tmp_path / "c.png", tmp_path / "d.png")
    np.testing.assert_array_equal(c2, color)
    np.testing.assert_array_equal(d2, quantize_depth(depth))  # what the trainer acts on
    assert np.abs(d2 - depth).max() <= 0.5e-5 + 1e-7


def test_plot_and_cli(tmp_path: Path, run_cli) -> None:
    run = fake_run(tmp_path)
    png = plot_run(run, tmp_path / "p.png", window=2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, _ = run_cli(["train-plot", run, "-o", tmp_path / "q.png", "--window", "3"])
    assert code == 0 and (tmp_path / "q.png").is_file() and "wrote" in out
    code, _, err = run_cli(["train-plot", tmp_path / "nothing"])
    assert code == 2 and "does not exist" in err
    code, _, err = run_cli(["train", "--arch", "fcn-160-4x", "--out", tmp_path / "x"])
    assert code == 2 and "did you mean 'fcn-160-4l'" in err
    code, _, err = run_cli(["train", "--resume"])
    assert code == 2 and "--out" in err
    code, _, err = run_cli(["train", "--iterations", "0", "--out", tmp_path / "y"])
    assert code == 2 and "iterations 0" in err
