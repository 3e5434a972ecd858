"""Deep Q-learning of push-and-grasp networks in edgeq's simulator (``edgeq train``).

Library use::

    from edgeq.train import TrainConfig, train

    result = train(TrainConfig(arch="fcn-160-4l", iterations=2500, seed=0), "runs/fcn-160-4l-s0")
    result.checkpoint            # runs/fcn-160-4l-s0/models/latest.pt, an edgeq checkpoint

The run folder follows VPG's log layout (see :mod:`edgeq.train.logger`), so ``edgeq calibrate
--data RUN`` reads its heightmaps directly. docs/training.md describes the algorithm.
"""

from __future__ import annotations

from .config import TrainConfig
from .logger import RunLogger, read_heightmap, read_log, success_rates
from .replay import RankReplay, Transition
from .resume import load_run_config
from .trainer import TrainResult, train

__all__ = [
    "RankReplay",
    "RunLogger",
    "TrainConfig",
    "TrainResult",
    "Transition",
    "load_run_config",
    "read_heightmap",
    "read_log",
    "success_rates",
    "train",
]
