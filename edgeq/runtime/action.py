"""The decision a policy step returns. Torch-free, Python 3.8 compatible."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple


@dataclass(frozen=True)
class Action:
    """One primitive at one heightmap pixel and rotation, with its robot-frame position.

    ``pixel`` is VPG's (the argmax cell; with ``primitive`` and ``rotation`` it is the action's
    key). ``position`` is where the gripper goes (:mod:`edgeq.runtime.target`): for a grasp the
    centre of the object under the cell when the jaws can take it there (else the cell's centre),
    z the height at that point; for a push the cell's centre at VPG's safe z. Cell centres are
    ``x = (col + 0.5) * res + xmin``, ``y = (row + 0.5) * res + ymin``.
    ``angle_deg = rotation * 360 / K``. A push starts at ``position`` and moves ``push_length``
    metres along ``direction``; a grasp closes the jaws across ``direction`` (the gripper's closing
    axis is the rotation angle, as in VPG).
    """

    primitive: str  # "push" | "grasp"
    rotation: int  # k in 0..K-1
    angle_deg: float
    pixel: Tuple[int, int]  # (row, col) in the heightmap
    q: float
    position: Tuple[float, float, float]  # metres, robot frame
    #: rotations the float twin re-scored in a refined INT8 step, best INT8 score first; () otherwise
    rescored: Tuple[int, ...] = ()

    @property
    def primitive_index(self) -> int:
        return 0 if self.primitive == "push" else 1

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_deg)

    @property
    def direction(self) -> Tuple[float, float]:
        """Unit (x, y) vector of the rotation angle in the robot frame."""
        a = self.angle_rad
        return (math.cos(a), math.sin(a))

    def key(self) -> Tuple[int, int, int, int]:
        """(primitive index, rotation, row, col): what "the same action" means."""
        return (self.primitive_index, self.rotation, self.pixel[0], self.pixel[1])

    def to_dict(self) -> dict:
        return {
            "primitive": self.primitive,
            "rotation": self.rotation,
            "angle_deg": self.angle_deg,
            "pixel": list(self.pixel),
            "q": self.q,
            "position": list(self.position),
            **({"rescored": list(self.rescored)} if self.rescored else {}),
        }
