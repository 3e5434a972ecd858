"""``evaluate --compare``: same scenarios and seeds for every model, paired differences by hand."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from edgeq.runtime.action import Action
from edgeq.sim.compare import compare
from tests.sim.test_evaluate import CentroidGrasp, action

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


class OffsetGrasp(CentroidGrasp):
    """Grasps 12 px beside the first block's centre: a worse scripted policy."""

    def step(self, color: np.ndarray, depth: np.ndarray) -> Action:
        a = super().step(color, depth)
        row, col = a.pixel
        return action("grasp", row, min(col + 12, depth.shape[1] - 1), depth)


def test_paired_difference_by_hand() -> None:
    res = compare(
        [CentroidGrasp(), OffsetGrasp()],
        scenarios=["cross", "tight-row"],
        runs=2,
        max_actions=6,
        max_failures=3,
        progress=False,
    )
    base, other = res.reports
    seeds = [[r.seed for s in rep.scenarios for r in s.runs] for rep in res.reports]
    assert seeds[0] == seeds[1] and len(set(seeds[0])) == 4  # paired: the same 4 runs
    b = [r for s in base.scenarios for r in s.runs]
    o = [r for s in other.scenarios for r in s.runs]
    d = [100.0 * (y.completed - x.completed) for x, y in zip(b, o)]
    diff = res.differences()[0]
    assert math.isclose(diff["completion"].mean, statistics.fmean(d))
    assert math.isclose(diff["completion"].se, statistics.stdev(d) / 2.0)
    g = [y.grasp_success - x.grasp_success for x, y in zip(b, o)]
    assert math.isclose(diff["grasp_success"].mean, statistics.fmean(g)) and diff["grasp_success"].n == 4
    assert diff["grasp_success"].mean < 0  # the offset policy grasps worse
    assert len(res.rows()) == 3


def test_cli_compare_writes_json_and_png(run_cli: Any, tmp_path: Path) -> None:
    out = tmp_path / "table2.json"
    code, stdout, err = run_cli(
        [
            "evaluate",
            "--compare",
            FIXTURES / "tiny-160.onnx",
            FIXTURES / "tiny-160.int8.onnx",
            "--scenarios",
            "cross",
            "--runs",
            "1",
            "--max-actions",
            "2",
            "--json",
            out,
            "--no-progress",
        ]
    )
    assert code == 0, err
    assert "paired" in stdout
    data = json.loads(out.read_text())
    assert data["baseline"].endswith("tiny-160.onnx")
    assert set(data["paired_difference_to_baseline"][data["models"][1]]) == {
        "completion",
        "grasp_success",
        "efficiency",
    }
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    code, _, err = run_cli(["evaluate", FIXTURES / "tiny-160.onnx", FIXTURES / "tiny-160.int8.onnx"])
    assert code == 2 and "add --compare" in err


def test_labels_are_the_shortest_distinct_path_tails() -> None:
    from edgeq.sim.compare import CompareReport

    assert CompareReport(["export/fp32.onnx", "export/int8.onnx"], []).labels() == ["fp32.onnx", "int8.onnx"]
    assert CompareReport(["runs/a/m.onnx", "runs/b/m.onnx"], []).labels() == ["a/m.onnx", "b/m.onnx"]
    assert CompareReport(["m.onnx", "m.onnx"], []).labels() == ["m.onnx", "m.onnx"]  # the same file twice
