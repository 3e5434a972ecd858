"""What an evaluation does (:class:`EvalOptions`): ``edgeq evaluate`` builds it,
:func:`edgeq.sim.evaluate.evaluate` takes it whole, and the recipe's ``evaluate`` keys are its fields."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from ..errors import EdgeqError

MAX_ACTIONS = 30
MAX_FAILURES = 10
DEFAULT_RUNS = 5  # VPG's n


def positive_int(name: str, value: Any, hi: int) -> int:
    """A count checked before any work: whole, >= 1 and <= ``hi`` (docs/robustness.md lists them)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise EdgeqError(f"{name} must be an integer >= 1, got {value!r}")
    if value > hi:
        raise EdgeqError(f"{name} must be an integer >= 1 and <= {hi:,}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class EvalOptions:
    """The options of one evaluation; :meth:`check` says which value is wrong, in one line."""

    #: the runtime backend of a model path (auto, torch, ort-fp32, ...)
    backend: str = "auto"
    #: None (the shipped 10), a folder, a file or name, ``vpg`` (VPG's test cases), or several names/files
    scenarios: Union[None, str, Tuple[str, ...]] = None
    #: runs per scenario; None: 5 (VPG's n), and 1 with ``random``
    runs: Optional[int] = None
    #: evaluate this many freshly spawned scenes instead, one run each
    random: Optional[int] = None
    #: action cap per run (a run at the cap fails)
    max_actions: int = MAX_ACTIONS
    #: consecutive failed actions that end a run
    max_failures: int = MAX_FAILURES
    #: seed of the pose jitter and the random scenes
    seed: int = 0
    #: an INT8 file's re-scoring by its float twin (``Runtime``'s ``refine``: auto, 0, k ...)
    refine: Union[str, int] = "auto"
    #: where the robot goes for the chosen cell (``Runtime``'s ``position``: object or vpg)
    position: str = "object"
    #: pose jitter of each run's blocks, metres
    jitter_m: float = 0.0005
    #: yaw jitter of each run's blocks, degrees
    jitter_deg: float = 1.0
    #: blocks in a random scene
    random_objects: int = 10

    def check(self) -> EvalOptions:
        """The options with their values checked (``runs`` filled in, numbers as floats); one
        EdgeqError naming the first bad field otherwise."""
        from ..runtime import bounds
        from ..runtime.target import check_position_rule

        if self.random is not None and self.runs not in (None, 1):
            raise EdgeqError(
                f"runs={self.runs} applies to scenario files; random={self.random} runs each "
                "of its scenes once"
            )
        if not isinstance(self.backend, str) or not self.backend.strip():
            raise EdgeqError(
                f"backend {self.backend!r} is not accepted; expected a backend name (edgeq backends)"
            )
        default = 1 if self.random is not None else DEFAULT_RUNS  # a checked copy checks again the same
        runs = positive_int("runs", default if self.runs is None else self.runs, bounds.MAX_RUNS)
        random = self.random
        out: Dict[str, Any] = dict(
            runs=runs,
            max_actions=positive_int("max_actions", self.max_actions, bounds.MAX_ACTIONS),
            max_failures=positive_int("max_failures", self.max_failures, bounds.MAX_ACTIONS),
            random=None if random is None else positive_int("random", random, bounds.MAX_RANDOM_SCENES),
            random_objects=positive_int("random_objects", self.random_objects, bounds.MAX_OBJECTS),
            seed=bounds.whole("seed", self.seed, 0, bounds.MAX_SEED),
            jitter_m=bounds.finite("jitter_m", self.jitter_m, 0.0, 0.05, unit="metres"),
            jitter_deg=bounds.finite("jitter_deg", self.jitter_deg, 0.0, 180.0, unit="degrees"),
        )
        check_position_rule(self.position)
        scenarios = self.scenarios
        if isinstance(scenarios, list):
            scenarios = tuple(scenarios)
        return dataclasses.replace(self, scenarios=scenarios, **out)


def eval_options(fields: Dict[str, Any]) -> EvalOptions:
    """:class:`EvalOptions` from a mapping of field names (a CLI's or a study's options); an
    unknown name is one line naming the fields."""
    names = [f.name for f in dataclasses.fields(EvalOptions)]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise EdgeqError(f"unknown evaluate option(s) {', '.join(unknown)}; valid: {', '.join(names)}")
    return EvalOptions(**fields)
