"""Live progress of a study: one line per trial (stage, iteration, success, ETA).

A Ray Tune callback, called in the driver. On a terminal the lines are a live block redrawn in
place (rich); otherwise (a log file, a pipe, CI) plain lines are printed: one when a trial starts,
changes stage, fails or finishes, and one every ``interval`` seconds per training trial.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable, Dict, Optional, Set

try:  # Ray is the optional extra: without it this module still imports (edgeq sweep says why it stops)
    from ray.tune import Callback
except ImportError:  # pragma: no cover - exercised by the no-Ray test through the CLI
    Callback = object  # type: ignore[misc,assignment]


def _pct(v: Optional[float]) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def _dur(s: Optional[float]) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class TrialProgress(Callback):  # type: ignore[misc]
    """Tune callback printing a line per trial; ``with progress:`` around ``Tuner.fit``."""

    def __init__(
        self,
        study: Any,
        echo: Callable[[str], None],
        enabled: bool = True,
        tty: Optional[bool] = None,
        skip: Optional[Set[str]] = None,
        interval: float = 15.0,
    ) -> None:
        self.names = [t.name for t in study.trials]
        self.echo, self.enabled, self.interval = echo, enabled, interval
        self.tty = sys.stdout.isatty() if tty is None else tty
        self.lines: Dict[str, str] = {
            n: "done earlier (kept)" if n in (skip or ()) else "pending" for n in self.names
        }
        self._stage: Dict[str, str] = {}
        self._last: Dict[str, float] = {}
        self._live: Any = None
        self._failures: Dict[str, int] = {}

    def __getstate__(self) -> Dict[str, Any]:  # Tune pickles its RunConfig; the printer stays here
        return {
            "names": self.names,
            "echo": print,
            "enabled": False,
            "interval": self.interval,
            "tty": False,
            "lines": {},
            "_stage": {},
            "_last": {},
            "_live": None,
            "_failures": {},
        }

    # -- display ---------------------------------------------------------------------------
    def __enter__(self) -> TrialProgress:
        if self.enabled and self.tty:
            from rich.live import Live

            self._live = Live(self._render(), refresh_per_second=2, transient=False)
            self._live.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.stop()
            self._live = None

    def _render(self) -> Any:
        from rich.table import Table

        table = Table(show_header=False, box=None, pad_edge=False)
        for n in self.names:
            table.add_row(n, self.lines.get(n, ""))
        return table

    def _show(self, name: str, text: str, force: bool) -> None:
        self.lines[name] = text
        if not self.enabled:
            return
        if self._live is not None:
            self._live.update(self._render())
            return
        now = time.monotonic()
        if force or now - self._last.get(name, 0.0) >= self.interval:
            self._last[name] = now
            self.echo(f"[{name}] {text}")

    # -- Tune's hooks ----------------------------------------------------------------------
    @staticmethod
    def _name(trial: Any) -> str:
        return str((getattr(trial, "config", None) or {}).get("trial", {}).get("name", trial))

    def on_trial_start(self, iteration: int, trials: Any, trial: Any, **info: Any) -> None:
        self._show(self._name(trial), "started", True)

    def on_trial_result(
        self, iteration: int, trials: Any, trial: Any, result: Dict[str, Any], **info: Any
    ) -> None:
        name, stage = self._name(trial), str(result.get("stage", ""))
        changed = self._stage.get(name) != stage
        self._stage[name] = stage
        if stage == "train":
            text = (
                f"train it {result.get('iteration')}/{result.get('iterations')} "
                f"grasp {_pct(result.get('grasp_success'))} "
                f"push {_pct(result.get('push_success'))} {result.get('s_per_iteration', 0):.2f} s/it "
                f"ETA {_dur(result.get('eta_s'))}"
            )
        elif stage == "done":
            text = "stages done"
        else:
            text = stage
        self._show(name, text, changed)

    def on_trial_complete(self, iteration: int, trials: Any, trial: Any, **info: Any) -> None:
        self._show(self._name(trial), "finished", True)

    def on_trial_recover(self, iteration: int, trials: Any, trial: Any, **info: Any) -> None:
        name = self._name(trial)
        self._failures[name] = self._failures.get(name, 0) + 1
        self._show(
            name, f"worker failed (failure {self._failures[name]}); retrying from its last checkpoint", True
        )

    def on_trial_error(self, iteration: int, trials: Any, trial: Any, **info: Any) -> None:
        self._show(self._name(trial), "failed (no retries left); see its error in the study summary", True)
