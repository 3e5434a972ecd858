"""Evaluate a policy in the simulator on the test scenarios (docs/design.md §5).

A run loads one scene, then repeats: heightmap -> ``policy.step`` (greedy, with the runtime's
second-best rule) -> execute the action. It is *completed* when no block is left; it *fails* when
a block leaves the workspace, after ``max_failures`` consecutive failed actions (a grasp that
holds nothing, a push that changes nothing), or at the ``max_actions`` cap (edgeq's addition, so
a dithering policy ends). The simulator is deterministic, so the runs of one scenario differ
only by a small seeded jitter of the block poses (0.5 mm, 1 degree by default).

Metrics, in percent, as VPG's evaluate.py: completion = completed runs / runs; grasp success =
successful grasps / grasp attempts, per run, then mean and std over the runs that grasped;
action efficiency = blocks / actions, per completed run, then mean and std. The overall line is
the mean and std over scenarios of the per-scenario values (over runs with ``random``).
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import EdgeqError
from ..fileio import PathLike, atomic_write_text
from ..progress import Bar
from .eval_options import MAX_ACTIONS, MAX_FAILURES, EvalOptions


@dataclass(frozen=True)
class MeanStd:
    """Mean and population std of ``n`` values (None when n = 0)."""

    mean: Optional[float]
    std: Optional[float]
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> MeanStd:
        vals = [float(v) for v in values]
        if not vals:
            return cls(None, None, 0)
        return cls(statistics.fmean(vals), statistics.pstdev(vals), len(vals))

    def text(self) -> str:
        return "-" if self.mean is None else f"{self.mean:.1f} ± {self.std:.1f}"


@dataclass(frozen=True)
class StepRecord:
    """One action: what it was, whether it worked, and where the time went."""

    primitive: str
    success: bool
    q: float
    heightmap_ms: float
    policy_ms: float
    sim_ms: float


@dataclass
class RunResult:
    scenario: str
    run: int
    seed: int
    num_objects: int
    completed: bool = False
    end_reason: str = ""
    grasps: int = 0
    grasp_successes: int = 0
    pushes: int = 0
    push_changes: int = 0
    steps: List[StepRecord] = field(default_factory=list)

    @property
    def actions(self) -> int:
        return len(self.steps)

    @property
    def grasp_success(self) -> Optional[float]:
        return 100.0 * self.grasp_successes / self.grasps if self.grasps else None

    @property
    def efficiency(self) -> Optional[float]:
        return 100.0 * self.num_objects / self.actions if self.completed and self.actions else None


@dataclass
class ScenarioResult:
    name: str
    runs: List[RunResult]

    @property
    def completion(self) -> float:
        return 100.0 * sum(r.completed for r in self.runs) / len(self.runs)

    @property
    def grasp_success(self) -> MeanStd:
        return MeanStd.of([r.grasp_success for r in self.runs if r.grasp_success is not None])

    @property
    def efficiency(self) -> MeanStd:
        return MeanStd.of([r.efficiency for r in self.runs if r.efficiency is not None])


@dataclass
class EvalReport:
    model: str
    backend: str
    config: Dict[str, Any]
    scenarios: List[ScenarioResult]

    def overall(self) -> Dict[str, MeanStd]:
        """Mean ± std over scenarios (over runs when the scenes were random)."""
        if self.config.get("random"):
            runs = [r for s in self.scenarios for r in s.runs]
            return {
                "completion": MeanStd.of([100.0 * r.completed for r in runs]),
                "grasp_success": MeanStd.of([r.grasp_success for r in runs if r.grasp_success is not None]),
                "efficiency": MeanStd.of([r.efficiency for r in runs if r.efficiency is not None]),
            }
        return {
            "completion": MeanStd.of([s.completion for s in self.scenarios]),
            "grasp_success": MeanStd.of([s.grasp_success.mean for s in self.scenarios if s.grasp_success.n]),
            "efficiency": MeanStd.of([s.efficiency.mean for s in self.scenarios if s.efficiency.n]),
        }

    def timing(self) -> Dict[str, Optional[float]]:
        """Median ms per step: heightmap, policy, sim (the primitive), and by primitive."""
        steps = [st for s in self.scenarios for r in s.runs for st in r.steps]

        def med(vals: List[float]) -> Optional[float]:
            return float(np.median(vals)) if vals else None

        return {
            "steps": float(len(steps)),
            "heightmap_ms": med([st.heightmap_ms for st in steps]),
            "policy_ms": med([st.policy_ms for st in steps]),
            "sim_ms": med([st.sim_ms for st in steps]),
            "push_ms": med([st.sim_ms for st in steps if st.primitive == "push"]),
            "grasp_ms": med([st.sim_ms for st in steps if st.primitive == "grasp"]),
        }

    def pushes(self) -> Dict[str, Any]:
        """Do the policy's pushes pay off? Counts over every run: pushes, the share that changed
        the scene (VPG's test), and the success of a grasp that directly follows a changing push
        against every other grasp (percent; None where there is none)."""
        actions = pushes = changed = 0
        after, other = [], []
        for s in self.scenarios:
            for r in s.runs:
                prev: Optional[StepRecord] = None
                for st in r.steps:
                    actions += 1
                    if st.primitive == "push":
                        pushes += 1
                        changed += st.success
                    else:
                        (
                            after if prev is not None and prev.primitive == "push" and prev.success else other
                        ).append(st.success)
                    prev = st

        def pct(part: float, whole: float) -> Optional[float]:
            return 100.0 * part / whole if whole else None

        return {
            "actions": actions,
            "pushes": pushes,
            "push_share": pct(pushes, actions),
            "push_changed": pct(changed, pushes),
            "grasp_after_changing_push": pct(sum(after), len(after)),
            "n_after": len(after),
            "grasp_otherwise": pct(sum(other), len(other)),
            "n_otherwise": len(other),
        }

    def pushes_text(self) -> str:
        p = self.pushes()

        def f(v: Optional[float]) -> str:
            return "-" if v is None else f"{v:.1f} %"

        if not p["pushes"]:
            return f"pushes: none in {p['actions']} actions"
        return (
            f"pushes: {p['pushes']} of {p['actions']} actions ({f(p['push_share'])}), "
            f"{f(p['push_changed'])} changed the scene; a grasp right after a changing push succeeded "
            f"{f(p['grasp_after_changing_push'])} (n={p['n_after']}), other grasps "
            f"{f(p['grasp_otherwise'])} (n={p['n_otherwise']})"
        )

    def rows(self) -> List[Tuple[str, str, str, str, str]]:
        """Table rows: scenario, runs, completion %, grasp success %, action efficiency %."""
        out = []
        for s in self.scenarios:
            out.append(
                (s.name, str(len(s.runs)), f"{s.completion:.1f}", s.grasp_success.text(), s.efficiency.text())
            )
        o = self.overall()
        n = sum(len(s.runs) for s in self.scenarios)
        out.append(
            ("overall", str(n), o["completion"].text(), o["grasp_success"].text(), o["efficiency"].text())
        )
        return out

    def to_dict(self) -> Dict[str, Any]:
        def scen(s: ScenarioResult) -> Dict[str, Any]:
            runs = []
            for r in s.runs:
                d = {k: v for k, v in asdict(r).items() if k != "steps"}
                d.update(
                    actions=r.actions,
                    grasp_success=r.grasp_success,
                    efficiency=r.efficiency,
                    steps=[asdict(st) for st in r.steps],
                )
                runs.append(d)
            return {
                "name": s.name,
                "completion": s.completion,
                "grasp_success": asdict(s.grasp_success),
                "efficiency": asdict(s.efficiency),
                "runs": runs,
            }

        return {
            "model": self.model,
            "backend": self.backend,
            "config": self.config,
            "metrics_unit": "percent",
            "overall": {k: asdict(v) for k, v in self.overall().items()},
            "overall_std_over": "runs" if self.config.get("random") else "scenarios",
            "timing_median_ms": self.timing(),
            "pushes": self.pushes(),
            "scenarios": [scen(s) for s in self.scenarios],
        }

    def save_json(self, path: PathLike) -> Path:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")
        return Path(path)


def _scenario_files(scenarios: Union[None, PathLike, Sequence[PathLike]]) -> List[Any]:
    """Parsed scenarios from None (the shipped 10), a folder, a file or name, or a list."""
    from . import parse_scenario, scenario_dir
    from .meshes import vpg_test_cases_dir

    if scenarios is None:
        items: List[Any] = sorted(scenario_dir().glob("*.txt"))
    elif isinstance(scenarios, (str, os.PathLike)):
        path = vpg_test_cases_dir() if os.fspath(scenarios) == "vpg" else Path(scenarios)
        if path.is_dir():
            items = sorted(path.glob("*.txt"))
            if not items:
                raise EdgeqError(f"scenario folder '{scenarios}' has no .txt scenario files")
        else:
            items = [scenarios]
    else:
        items = list(scenarios)
        if not items:
            raise EdgeqError("scenarios is an empty list; give names, files or a folder")
    return [parse_scenario(s) for s in items]


def _load_policy(policy: Any, options: EvalOptions) -> Tuple[Any, str]:
    if isinstance(policy, (str, os.PathLike)):
        from ..runtime.runtime import Runtime

        rt = Runtime(policy, backend=options.backend, refine=options.refine, position=options.position)
        return rt, os.fspath(policy)
    if not (callable(getattr(policy, "step", None)) and callable(getattr(policy, "reset", None))):
        raise EdgeqError(
            f"policy must be a model path or an object with step(color, depth) and reset(), "
            f"got {type(policy).__name__}"
        )
    return policy, type(policy).__name__


def run_episode(
    env: Any, policy: Any, result: RunResult, max_actions: int = MAX_ACTIONS, max_failures: int = MAX_FAILURES
) -> RunResult:
    """Act in ``env`` (already holding the scene) until cleared or failed; fills ``result``."""
    policy.reset()
    failures = 0
    while True:
        if env.num_objects_in_workspace() == 0:
            result.completed, result.end_reason = True, "cleared"
            return result
        if result.actions >= max_actions:
            result.end_reason = f"action cap ({max_actions})"
            return result
        t0 = time.perf_counter()
        color, depth = env.heightmap()
        t1 = time.perf_counter()
        action = policy.step(color, depth)
        t2 = time.perf_counter()
        outcome = env.execute(action)
        t3 = time.perf_counter()
        ok = bool(outcome.success)
        if action.primitive == "grasp":
            result.grasps += 1
            result.grasp_successes += ok
        else:
            result.pushes += 1
            result.push_changes += ok
        result.steps.append(
            StepRecord(
                action.primitive,
                ok,
                float(getattr(action, "q", float("nan"))),
                (t1 - t0) * 1e3,
                (t2 - t1) * 1e3,
                (t3 - t2) * 1e3,
            )
        )
        failures = 0 if ok else failures + 1
        if env.objects_outside_workspace():
            result.end_reason = "a block left the workspace"
            return result
        if failures >= max_failures:
            result.end_reason = f"{max_failures} consecutive failed actions"
            return result


def evaluate(
    policy: Any,
    options: Optional[EvalOptions] = None,
    progress: bool = True,
) -> EvalReport:
    """Run ``policy`` (a model path for :class:`edgeq.Runtime`, or any object with
    ``step(color, depth) -> action`` and ``reset()``) on scenarios and report the metrics.

    ``options`` (:class:`EvalOptions`, checked here before any work): ``runs`` per scenario
    (default 5, VPG's n); ``random`` = N evaluates N freshly spawned scenes of ``random_objects``
    blocks instead, one run each (``runs`` must then be left out or 1); ``backend``, ``refine`` and
    ``position`` open a model path's ``Runtime`` (refine: auto = the file's default, 0 = plain INT8,
    k = the k best rotations).
    """
    if options is not None and not isinstance(options, EvalOptions):
        raise EdgeqError(f"options {options!r} is not accepted; expected an EvalOptions")
    opts = (options or EvalOptions()).check()
    scenes = [] if opts.random else _scenario_files(opts.scenarios)
    pol, model_name = _load_policy(policy, opts)
    owned = pol is not policy  # a Runtime we opened, so we close it
    plan = _plan(scenes, opts.runs, opts.random)
    config = {
        "runs": 1 if opts.random else opts.runs,
        "random": opts.random,
        "max_actions": opts.max_actions,
        "max_failures": opts.max_failures,
        "seed": opts.seed,
        "jitter_m": opts.jitter_m,
        "jitter_deg": opts.jitter_deg,
        "random_objects": opts.random_objects if opts.random else None,
        "refine": str(opts.refine),
        "position": opts.position,
        "runtime": pol.describe() if callable(getattr(pol, "describe", None)) else type(pol).__name__,
    }
    try:
        results = _run_plan(plan, pol, config, progress)
    finally:
        if owned and callable(getattr(pol, "close", None)):
            pol.close()
    return EvalReport(model_name, opts.backend, config, results)


def run_seed(seed: int, index: int, run: int) -> int:
    """Seed of run ``run`` of scenario ``index``: the same for every model (paired comparisons)."""
    return int(np.random.SeedSequence([seed, index, run]).generate_state(1)[0])


def _plan(scenes: List[Any], runs: int, random: Optional[int]) -> List[Tuple[str, Any, int, int]]:
    """(scenario name, scenario or None for a random scene, index, run) of every run, in order."""
    if random:
        return [("random", None, i, 0) for i in range(random)]
    return [(sc.name, sc, i, r) for i, sc in enumerate(scenes) for r in range(runs)]


def _run_plan(
    plan: List[Tuple[str, Any, int, int]], policy: Any, config: Dict[str, Any], progress: bool
) -> List[ScenarioResult]:
    """Load each planned scene (jittered by its run seed), run the policy on it, collect results."""
    from . import SimEnv

    results: Dict[str, ScenarioResult] = {}
    bar = None
    jitter_rad = float(np.radians(config["jitter_deg"]))
    try:
        with SimEnv(seed=config["seed"], num_objects=config["random_objects"] or 10) as env:
            bar = Bar("evaluate", len(plan)) if progress else None  # after pybullet loads (else one line)
            for name, sc, index, run in plan:
                seed = run_seed(config["seed"], index, run)
                if sc is None:
                    env.reset(seed=seed)
                    name = f"random-{index}"
                else:
                    env.load_scenario(sc, jitter_m=config["jitter_m"], jitter_rad=jitter_rad, seed=seed)
                res = RunResult(
                    name if sc is not None else "random",
                    run if sc is not None else index,
                    seed,
                    env.num_objects_in_workspace(),
                )
                run_episode(env, policy, res, config["max_actions"], config["max_failures"])
                results.setdefault(res.scenario, ScenarioResult(res.scenario, [])).runs.append(res)
                if bar is not None:
                    bar.advance(1, f"{name} run {run + 1}: {res.end_reason}")
    finally:
        if bar is not None:
            bar.close()
    return list(results.values())
