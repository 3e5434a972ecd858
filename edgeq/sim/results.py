"""What the simulator reports: blocks, primitive outcomes, and VPG's training-loop rules."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..errors import EdgeqError

Vec3 = Tuple[float, float, float]

EMPTY_DEPTH_M = 0.02  # VPG's "empty" test: fewer than EMPTY_PIXELS cells above 2 cm
EMPTY_PIXELS = 300


@dataclass(frozen=True)
class SimObject:
    """One block: ``name`` is unique in the scene (``shape#index``)."""

    name: str
    shape: str
    rgb: Tuple[int, int, int]
    body: int


@dataclass(frozen=True)
class PushResult:
    """A push: ``changed`` is VPG's change test on the depth heightmap (its reward)."""

    changed: bool
    changed_pixels: int
    start: Vec3  # fingertip point where the push began
    end: Vec3  # where it ended (clamped to the workspace, as VPG does)
    angle_rad: float
    sim_ms: float
    primitive: str = "push"

    @property
    def success(self) -> bool:
        return self.changed


@dataclass(frozen=True)
class GraspResult:
    """A grasp: ``success`` when both fingers still touch a block after lifting, jaw not shut."""

    success: bool
    opening: float  # metres between the fingers after lifting
    object_name: Optional[str]  # the block removed from the scene on success
    position: Vec3  # fingertip point of the closing
    angle_rad: float
    sim_ms: float
    primitive: str = "grasp"


def should_reset(depth: np.ndarray, actions_without_reward: int, limit: int = 10) -> bool:
    """VPG's reset rule: the heightmap is empty (< 300 cells above 2 cm) or more than ``limit``
    actions in a row earned no reward."""
    empty = int(np.count_nonzero(depth > EMPTY_DEPTH_M)) < EMPTY_PIXELS
    return empty or actions_without_reward > limit


def spawn_scale_at(step: int, total_steps: int, start: float = 1.0, end: float = 0.5) -> float:
    """Spawn-area scale shrinking quadratically from ``start`` to ``end`` over training."""
    if total_steps <= 0:
        raise EdgeqError(f"total_steps must be > 0, got {total_steps}")
    t = min(max(step / total_steps, 0.0), 1.0)
    return start + (end - start) * t * t
