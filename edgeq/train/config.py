"""Options of a training run: one dataclass, one docstring per field (docs/design.md §4).

Defaults are the paper's and VPG's values; fields that neither fixes (target sync interval,
checkpoint cadence, spawn schedule length) say so. A run folder keeps its config as
``config.json``, so ``--resume`` continues with exactly the options it started with.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict

from ..errors import EdgeqError


@dataclass(frozen=True)
class TrainConfig:
    """Deep Q-learning of a push-and-grasp network in the PyBullet simulator."""

    arch: str = "fcn-160-4l"
    """Zoo architecture to train (``edgeq models``)."""
    iterations: int = 2500
    """Actions to execute in total (one iteration = one action + one SGD update)."""
    seed: int = 0
    """Seeds the initial weights, the exploration and replay draws, and every scene."""
    num_objects: int = 10
    """Blocks dropped into a new scene (VPG: 10)."""
    blocks: str = "edgeq"
    """Block set of the scenes: ``edgeq`` (seven prisms, 2.5-5 cm) or ``vpg`` (VPG's 8 meshes, 2.5-10 cm)."""

    gamma: float = 0.5
    """Discount of the Q-learning target ``y = r + gamma * max Q_target(s')`` (VPG: 0.5)."""
    lr: float = 1e-4
    """SGD learning rate (VPG: 1e-4)."""
    momentum: float = 0.9
    """SGD momentum (VPG: 0.9)."""
    weight_decay: float = 2e-5
    """SGD weight decay (VPG: 2e-5)."""
    huber_beta: float = 1.0
    """Transition point of the Huber (smooth L1) loss; 1.0 is torch's and VPG's default."""
    target_sync_every: int = 100
    """Copy the online weights into the target network after this many updates (the paper
    keeps a fixed target network between updates but gives no interval; VPG had none)."""

    target_network: bool = True
    """Targets from a target network synced every ``target_sync_every`` updates (the paper).
    False: from the online network before the update (VPG), whose forward pass on s' also
    chooses the next action, one update late as in VPG: one 16-rotation forward per iteration
    instead of two."""

    epsilon_start: float = 0.5
    """Exploration probability at iteration 0: ``max(start * decay**t, min)`` (VPG)."""
    epsilon_decay: float = 0.9998
    """Per-iteration decay of the exploration probability (VPG: 0.9998)."""
    epsilon_min: float = 0.1
    """Floor of the exploration probability (VPG: 0.1)."""

    replay_samples: int = 1
    """Past transitions replayed per iteration besides the current one (VPG: 1)."""
    replay_power: float = 2.0
    """Rank-based sampling exponent: rank fraction ~ numpy ``power(a)`` over |TD| ascending,
    so a transition's chance grows with its rank (VPG: 2)."""
    replay_balance: bool = True
    """Replay only transitions of the current action's primitive whose reward differs from
    the current one (VPG's rule: successes and failures get trained side by side)."""
    replay_refresh_targets: bool = True
    """Recompute a replayed transition's target with the current target network (standard
    DQN). False reuses the target stored when it was executed (VPG's behaviour, cheaper)."""

    grasp_reward: float = 1.0
    """Reward of a successful grasp (VPG: 1)."""
    push_reward: float = 0.5
    """Reward of a push that changed the depth heightmap (VPG: 0.5)."""
    reset_after_no_reward: int = 10
    """New scene after more than this many actions in a row without reward (VPG: 10)."""
    spawn_scale_start: float = 1.0
    """Spawn-area scale at iteration 0 (1 = VPG's area: workspace less a 10 cm margin)."""
    spawn_scale_end: float = 0.5
    """Spawn-area scale at the end of the schedule (the area shrinks quadratically)."""
    spawn_schedule_iterations: int = 2500
    """Iterations over which the spawn area shrinks; it stays at ``spawn_scale_end`` after."""

    packed_share: float = 0.0
    """Share of new scenes that are packed (``SimEnv.reset_packed``: 1-3 clusters of blocks
    side by side, touching) instead of VPG's random drop; drawn per scene from its seed."""

    bn_init_scenes: int = 4
    """Scenes whose 16-rotation batches set the BatchNorm statistics before training. The
    network then trains and acts in eval() mode, exactly as edgeq deploys it (VPG ran
    BatchNorm with batch statistics throughout and never called eval())."""
    threads: int = 1
    """torch CPU threads (the simulator is single-threaded)."""
    checkpoint_every: int = 50
    """Write ``models/latest.pt``, the resume state and ``training.png`` every this many
    iterations (and at the end)."""
    snapshot_every: int = 500
    """Also keep ``models/snapshot-%06d.pt`` every this many iterations (0: never)."""
    success_window: int = 200
    """Iterations over which running grasp / push success is measured (paper Figure 7)."""
    log_every: int = 10
    """Append a progress line to ``progress.log`` every this many iterations."""

    def __post_init__(self) -> None:
        from ..models import model_info

        model_info(self.arch)  # unknown arch -> did-you-mean error
        checks = [
            ("iterations", self.iterations >= 1, ">= 1"),
            ("num_objects", 1 <= self.num_objects <= 50, "1..50"),
            ("blocks", self.blocks in ("edgeq", "vpg"), "edgeq or vpg"),
            ("gamma", 0.0 <= self.gamma < 1.0, "in [0, 1)"),
            ("lr", self.lr > 0, "> 0"),
            ("momentum", 0.0 <= self.momentum < 1.0, "in [0, 1)"),
            ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("huber_beta", self.huber_beta > 0, "> 0"),
            ("target_sync_every", self.target_sync_every >= 1, ">= 1"),
            ("epsilon_start", 0.0 <= self.epsilon_start <= 1.0, "in [0, 1]"),
            ("epsilon_decay", 0.0 < self.epsilon_decay <= 1.0, "in (0, 1]"),
            ("epsilon_min", 0.0 <= self.epsilon_min <= 1.0, "in [0, 1]"),
            ("replay_samples", self.replay_samples >= 0, ">= 0"),
            ("replay_power", self.replay_power > 0, "> 0"),
            ("reset_after_no_reward", self.reset_after_no_reward >= 1, ">= 1"),
            ("spawn_scale_start", 0.0 < self.spawn_scale_start <= 1.5, "in (0, 1.5]"),
            ("spawn_scale_end", 0.0 < self.spawn_scale_end <= 1.5, "in (0, 1.5]"),
            ("spawn_schedule_iterations", self.spawn_schedule_iterations >= 1, ">= 1"),
            ("packed_share", 0.0 <= self.packed_share <= 1.0, "in [0, 1]"),
            ("bn_init_scenes", self.bn_init_scenes >= 0, ">= 0"),
            ("threads", self.threads >= 1, ">= 1"),
            ("checkpoint_every", self.checkpoint_every >= 1, ">= 1"),
            ("snapshot_every", self.snapshot_every >= 0, ">= 0"),
            ("success_window", self.success_window >= 1, ">= 1"),
            ("log_every", self.log_every >= 1, ">= 1"),
        ]
        bad = [f"{name} {getattr(self, name)!r} (valid: {rule})" for name, ok, rule in checks if not ok]
        if bad:
            raise EdgeqError("invalid training config: " + "; ".join(bad))

    def epsilon(self, iteration: int) -> float:
        """Exploration probability at ``iteration``: ``max(start * decay**t, min)``."""
        return max(self.epsilon_start * self.epsilon_decay**iteration, self.epsilon_min)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise EdgeqError(f"unknown training config field(s) {unknown}; valid: {sorted(names)}")
        try:
            return cls(**d)
        except TypeError as e:
            raise EdgeqError(f"invalid training config: {e}") from None

    def replace(self, **changes: Any) -> TrainConfig:
        d = self.to_dict()
        d.update(changes)
        return type(self).from_dict(d)
