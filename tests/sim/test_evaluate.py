"""edgeq.sim.evaluate and the CLI (evaluate, sim show): metrics, end rules, bad input, end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Tuple

import numpy as np
import pytest

from edgeq.errors import EdgeqError
from edgeq.runtime.action import Action
from edgeq.runtime.spec import DEFAULT_RESOLUTION, DEFAULT_WORKSPACE
from edgeq.sim.eval_options import EvalOptions
from edgeq.sim.evaluate import evaluate

(XMIN, XMAX), (YMIN, _), (ZMIN, _) = DEFAULT_WORKSPACE


def action(primitive: str, row: int, col: int, depth: np.ndarray, angle_deg: float = 0.0) -> Action:
    pos = (col * DEFAULT_RESOLUTION + XMIN, row * DEFAULT_RESOLUTION + YMIN, float(depth[row, col]) + ZMIN)
    return Action(primitive, int(angle_deg // 22.5), angle_deg, (row, col), 0.0, pos)


class CentroidGrasp:
    """Grasps the centre of the first block it sees (a scripted policy, not a network)."""

    def reset(self) -> None:
        pass

    def step(self, color: np.ndarray, depth: np.ndarray) -> Action:
        import cv2

        n, labels, _, centroids = cv2.connectedComponentsWithStats((depth > 0.01).astype(np.uint8))
        if n < 2:
            return action("grasp", 0, 0, depth)
        col, row = (int(round(v)) for v in centroids[1])
        return action("grasp", row, col, depth)


class Fixed:
    """Always the same primitive at the same pixel."""

    def __init__(self, primitive: str, pixel: Tuple[int, int]) -> None:
        self.primitive, self.pixel = primitive, pixel

    def reset(self) -> None:
        pass

    def step(self, color: np.ndarray, depth: np.ndarray) -> Action:
        return action(self.primitive, *self.pixel, depth)


@pytest.fixture
def isolated(tmp_path: Path) -> Path:
    path = tmp_path / "three-cubes.txt"
    path.write_text(
        "".join(
            f"cube 0.2 0.4 0.8 {x} {y} 0.0155 0 0 0\n" for x, y in [(-0.6, -0.1), (-0.5, 0.08), (-0.38, 0.0)]
        )
    )
    return path


def test_scripted_policy_clears_isolated_blocks(isolated: Path, tmp_path: Path) -> None:
    rep = evaluate(CentroidGrasp(), EvalOptions(scenarios=isolated, runs=2), progress=False)
    [sc] = rep.scenarios
    assert sc.name == "three-cubes" and len(sc.runs) == 2
    for run in sc.runs:
        assert run.completed and run.end_reason == "cleared"
        assert (run.actions, run.grasps, run.grasp_successes, run.num_objects) == (3, 3, 3, 3)
    assert sc.completion == 100.0 and sc.grasp_success.mean == 100.0 and sc.efficiency.mean == 100.0
    assert sc.runs[0].seed != sc.runs[1].seed  # the two runs got different pose jitter
    d = json.loads(rep.save_json(tmp_path / "r.json").read_text())
    assert d["overall"]["completion"]["mean"] == 100.0 and d["overall_std_over"] == "scenarios"
    assert d["scenarios"][0]["runs"][0]["steps"][0]["primitive"] == "grasp"
    assert d["timing_median_ms"]["grasp_ms"] > 0 and d["timing_median_ms"]["policy_ms"] >= 0


def test_run_fails_after_10_consecutive_failed_actions(isolated: Path) -> None:
    rep = evaluate(
        Fixed("grasp", (5, 5)), EvalOptions(scenarios=isolated, runs=1, max_actions=30), progress=False
    )
    run = rep.scenarios[0].runs[0]
    assert not run.completed and run.end_reason == "10 consecutive failed actions"
    assert run.actions == 10 and run.grasp_success == 0.0 and run.efficiency is None
    assert rep.rows()[-1] == ("overall", "1", "0.0 ± 0.0", "0.0 ± 0.0", "-")


def test_run_fails_at_the_action_cap(isolated: Path) -> None:
    rep = evaluate(
        Fixed("grasp", (5, 5)), EvalOptions(scenarios=isolated, runs=1, max_actions=3), progress=False
    )
    assert rep.scenarios[0].runs[0].end_reason == "action cap (3)"
    assert rep.scenarios[0].runs[0].actions == 3


def test_run_fails_when_a_block_leaves_the_workspace(tmp_path: Path) -> None:
    path = tmp_path / "edge.txt"
    path.write_text(f"cube 1 0 0 {XMAX - 0.02} 0 0.0155 0 0 0\n")
    row, col = int(round(-YMIN / DEFAULT_RESOLUTION)), int(round((XMAX - 0.07 - XMIN) / DEFAULT_RESOLUTION))
    rep = evaluate(Fixed("push", (row, col)), EvalOptions(scenarios=path, runs=1), progress=False)
    run = rep.scenarios[0].runs[0]
    assert run.end_reason == "a block left the workspace" and not run.completed
    assert run.pushes >= 1


def test_random_scenes(tmp_path: Path) -> None:
    rep = evaluate(CentroidGrasp(), EvalOptions(random=2, max_actions=2, random_objects=4), progress=False)
    assert [s.name for s in rep.scenarios] == ["random"]
    assert len(rep.scenarios[0].runs) == 2 and rep.config["random"] == 2
    assert rep.scenarios[0].runs[0].seed != rep.scenarios[0].runs[1].seed
    assert rep.to_dict()["overall_std_over"] == "runs"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"runs": 0}, "runs must be an integer >= 1, got 0"),
        ({"runs": "5"}, "runs must be an integer >= 1, got '5'"),
        ({"random": 2, "runs": 3}, "runs=3 applies to scenario files"),
        ({"max_actions": -1}, "max_actions must be an integer >= 1, got -1"),
        ({"scenarios": "no-such-scenario"}, "unknown scenario 'no-such-scenario'"),
    ],
)
def test_bad_input(kwargs: Any, message: str) -> None:
    with pytest.raises(EdgeqError, match=message):
        evaluate(CentroidGrasp(), EvalOptions(**kwargs), progress=False)


def test_policy_without_step_is_refused() -> None:
    with pytest.raises(EdgeqError, match="object with step.*got int"):
        evaluate(3, EvalOptions(scenarios="cross"), progress=False)


# -- through the real Runtime and the CLI --------------------------------------------------------
@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edgeq.models.checkpoint import init_checkpoint

    return init_checkpoint(tmp_path_factory.mktemp("model") / "fcn-80-5l.pt", "fcn-80-5l", seed=0)


def test_cli_evaluate_end_to_end(run_cli: Any, model_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    code, stdout, err = run_cli(
        [
            "evaluate",
            model_path,
            "--backend",
            "torch",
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
    assert "cross" in stdout and "overall" in stdout and "median ms per step" in stdout
    d = json.loads(out.read_text())
    assert d["model"] == str(model_path) and d["config"]["max_actions"] == 2
    [run] = d["scenarios"][0]["runs"]
    assert run["scenario"] == "cross" and 1 <= run["actions"] <= 2
    assert set(d["overall"]) == {"completion", "grasp_success", "efficiency"}
    assert all(math.isfinite(s["q"]) for s in run["steps"])  # real Q values from the network


def test_cli_bad_runs_is_one_line_error(run_cli: Any, model_path: Path) -> None:
    code, _, err = run_cli(["evaluate", model_path, "--scenarios", "cross", "--runs", "0"])
    assert code == 2 and err.strip() == "error: runs must be an integer >= 1, got 0"
    code, _, err = run_cli(["evaluate", model_path, "--scenarios", "crosss", "--runs", "1"])
    assert code == 2 and err.startswith("error: unknown scenario 'crosss'; did you mean 'cross'")
    assert err.count("\n") == 1


def test_cli_sim_show_with_q_maps(run_cli: Any, model_path: Path, tmp_path: Path) -> None:
    import cv2

    code, stdout, err = run_cli(
        ["sim", "show", "--scenario", "cross", "--model", model_path, "--backend", "torch", "-o", tmp_path]
    )
    assert code == 0, err
    for name in ("scene", "color", "depth", "heightmap", "q_push", "q_grasp", "decision"):
        img = cv2.imread(str(tmp_path / f"{name}.png"))
        assert img is not None and img.std() > 0, name
    assert cv2.imread(str(tmp_path / "color.png")).shape == (224, 224, 3)  # the raw heightmap, a pixel a cell
    assert "target: " in stdout
    code, _, err = run_cli(["sim", "show", "--scenario", "cross", "--seed", "1", "-o", tmp_path])
    assert code == 2 and "give --scenario or --seed, not both" in err


def test_push_payoff_counts_by_hand() -> None:
    from edgeq.sim.evaluate import EvalReport, RunResult, ScenarioResult, StepRecord

    def st(prim: str, ok: bool) -> StepRecord:
        return StepRecord(prim, ok, 0.0, 0.0, 0.0, 0.0)

    # run 1: push(changed) grasp(ok) push(no change) grasp(fail) grasp(ok)
    # run 2: grasp(fail) push(changed) push(changed) grasp(fail)
    r1 = RunResult(
        "a",
        0,
        0,
        3,
        steps=[st("push", True), st("grasp", True), st("push", False), st("grasp", False), st("grasp", True)],
    )
    r2 = RunResult(
        "a", 1, 1, 3, steps=[st("grasp", False), st("push", True), st("push", True), st("grasp", False)]
    )
    p = EvalReport("m", "b", {}, [ScenarioResult("a", [r1, r2])]).pushes()
    assert (p["actions"], p["pushes"]) == (9, 4)
    assert p["push_share"] == pytest.approx(100 * 4 / 9) and p["push_changed"] == pytest.approx(75.0)
    # after a changing push: r1 grasp 1 (ok) and r2 grasp 2 (fail); the others: r1 grasps 2-3, r2 grasp 1
    assert (p["n_after"], p["grasp_after_changing_push"]) == (2, pytest.approx(50.0))
    assert (p["n_otherwise"], p["grasp_otherwise"]) == (3, pytest.approx(100 / 3))


def test_options_object_and_a_mapping_of_fields_run_the_same_evaluation(isolated: Path) -> None:
    from dataclasses import FrozenInstanceError

    from edgeq.sim.eval_options import eval_options

    opts = EvalOptions(scenarios=str(isolated), runs=1, max_actions=4, seed=3)
    a = evaluate(CentroidGrasp(), opts, progress=False)
    fields = {"scenarios": str(isolated), "runs": 1, "max_actions": 4, "seed": 3}
    b = evaluate(CentroidGrasp(), eval_options(fields), progress=False)
    assert a.config == b.config and a.config["max_actions"] == 4 and a.config["seed"] == 3
    assert [r.seed for s in a.scenarios for r in s.runs] == [r.seed for s in b.scenarios for r in s.runs]
    assert opts.check().runs == 1 and EvalOptions().check().runs == 5
    with pytest.raises(FrozenInstanceError):
        opts.runs = 2  # type: ignore[misc]
    with pytest.raises(EdgeqError, match="unknown evaluate option.*runz; valid: backend, scenarios"):
        eval_options({"runz": 1})
    with pytest.raises(EdgeqError, match="expected an EvalOptions"):
        evaluate(CentroidGrasp(), {"runs": 1}, progress=False)  # type: ignore[arg-type]
    with pytest.raises(EdgeqError, match="position"):
        EvalOptions(position="corner").check()


def test_checked_options_check_again_the_same() -> None:
    from edgeq.sim.evaluate import EvalOptions

    for opts in (EvalOptions(random=2), EvalOptions(runs=3), EvalOptions()):
        once = opts.check()
        assert once.check() == once
    assert EvalOptions(random=2).check().runs == 1
