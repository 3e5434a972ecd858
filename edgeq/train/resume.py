"""Continuing an interrupted run: the resume file and the run's saved config.

``models/resume.pt`` holds, besides the weights, everything else continuing needs: the
optimizer (momentum buffers), the target network, the replay memory's transitions and
priorities, the counters and the RNG states. The heightmaps it refers to stay in the run folder.
It is a plain dict read with ``torch.load(weights_only=True)``, like every edgeq checkpoint.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch

from ..errors import EdgeqError, first_line
from ..fileio import atomic_path
from .config import TrainConfig
from .qlearning import QLearner
from .replay import RankReplay

RESUME_FORMAT = "edgeq-train-resume"
#: Fields a resumed run may change; all others must equal the run's saved config.
RESUMABLE_CHANGES = ("iterations", "threads", "checkpoint_every", "snapshot_every", "log_every")


def load_run_config(run_dir: Union[str, Path]) -> TrainConfig:
    """The TrainConfig a run folder was started with (its ``config.json``)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise EdgeqError(
            f"'{run_dir}' has no config.json; it is not an edgeq training run (nothing to resume)"
        )
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as e:
        raise EdgeqError(f"'{path}' is not valid JSON: {e}") from None
    return TrainConfig.from_dict(d)


def check_resumable(config: TrainConfig, saved: TrainConfig, run_dir: Path) -> None:
    """Refuse to continue a run with options other than :data:`RESUMABLE_CHANGES` changed."""
    a, b = config.to_dict(), saved.to_dict()
    diff = [f"{k} {a[k]!r} (run has {b[k]!r})" for k in a if k not in RESUMABLE_CHANGES and a[k] != b[k]]
    if diff:
        raise EdgeqError(f"cannot resume '{run_dir}' with different options: {'; '.join(diff)}")


@dataclass(frozen=True)
class ResumePoint:
    """Where a run stands in its resume file: ``iteration`` iterations done, in ``episode``, after
    ``wall_s`` seconds of training."""

    iteration: int
    episode: int
    wall_s: float


def save_resume(
    path: Path,
    learner: QLearner,
    replay: RankReplay,
    rng: np.random.Generator,
    point: ResumePoint,
    config: TrainConfig,
) -> None:
    """Write the resume state at ``point``, atomically."""
    payload = {
        "format": RESUME_FORMAT,
        "version": 1,
        "iteration": point.iteration,
        "episode": point.episode,
        "wall_s": point.wall_s,
        "updates": learner.updates,
        "target_version": learner.target_version,
        "model": learner.model.state_dict(),
        "target": learner.target.state_dict(),
        "optimizer": learner.optimizer.state_dict(),
        "replay": replay.state_dict(),
        "numpy_rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "python_rng": random.getstate(),
        "config": config.to_dict(),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_resume(path: Path, learner: QLearner, replay: RankReplay, rng: np.random.Generator) -> ResumePoint:
    """Restore networks, optimizer, replay and RNGs from ``path``; returns where the run stands."""
    if not path.is_file():
        raise EdgeqError(f"'{path}' does not exist; the run stopped before its first checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unreadable, truncated or foreign content: one line for the user
        raise EdgeqError(f"cannot read resume state '{path}': {first_line(e)}") from None
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT:
        raise EdgeqError(f"'{path}' is not an edgeq training resume file")
    learner.model.load_state_dict(state["model"])
    learner.target.load_state_dict(state["target"])
    learner.optimizer.load_state_dict(state["optimizer"])
    learner.updates, learner.target_version = int(state["updates"]), int(state["target_version"])
    replay.load_state_dict(state["replay"])
    replay.truncate(int(state["iteration"]))
    rng.bit_generator.state = state["numpy_rng"]
    torch.set_rng_state(state["torch_rng"])
    random.setstate(_tuplify(state["python_rng"]))
    return ResumePoint(state["iteration"], state["episode"], state["wall_s"])


def _tuplify(x: Any) -> Any:
    return tuple(_tuplify(v) for v in x) if isinstance(x, (list, tuple)) else x
