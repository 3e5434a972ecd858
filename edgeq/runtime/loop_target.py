"""The target choice of :class:`edgeq.ClosedLoop`: what a controller follows after each decision.

Per frame: the heightmap (a camera frame's is built as ``Runtime.step_camera`` builds it, with
the same checks), one runtime step with the no-repeat rule off (``previous=None``: a still block
must keep its target), the raw target (``track="grasp"``, the paper's: the best grasp even when
a push scores higher; ``track="best"``: whatever primitive wins), and the smoothed target (One
Euro on position and on the angle modulo its period, :mod:`edgeq.runtime.filters`).
Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Tuple

import numpy as np

from ..errors import EdgeqError
from .action import Action
from .filters import Smoothing, TargetFilter

TRACK_MODES = ("grasp", "best")


@dataclass(frozen=True)
class Target:
    """What a controller follows: robot-frame position (m), angle (deg), primitive, Q value."""

    position: Tuple[float, float, float]
    angle_deg: float
    primitive: str
    q: float
    stamp: float  # capture time of the frame it was decided on

    def to_dict(self) -> Dict[str, Any]:
        return {
            "position": list(self.position),
            "angle_deg": self.angle_deg,
            "primitive": self.primitive,
            "q": self.q,
            "stamp": self.stamp,
        }


class TargetChooser:
    """Frame -> (action, raw target, smoothed target) on one runtime; :meth:`reset` between runs."""

    def __init__(self, runtime: Any, track: str, smoothing: Smoothing) -> None:
        if track not in TRACK_MODES:
            raise EdgeqError(f"track '{track}' is not accepted; valid: {', '.join(TRACK_MODES)}")
        self.runtime = runtime
        self.track = track
        self.smoothing = smoothing
        self.filter = TargetFilter(smoothing)

    def reset(self) -> None:
        self.filter.reset()

    def __call__(self, frame: Any) -> Tuple[Action, Target, Target]:
        color, depth = frame.color, frame.depth
        if frame.intrinsics is not None or frame.pose is not None:
            color, depth = self.heightmap(frame)
        action = self.runtime.step(color, depth, previous=None)
        raw = self.raw_target(action, depth, frame.stamp)
        pos, ang = self.filter(raw.position, raw.angle_deg, frame.stamp)
        return action, raw, Target(pos, ang, raw.primitive, raw.q, frame.stamp)

    def heightmap(self, frame: Any) -> Tuple[np.ndarray, np.ndarray]:
        """A camera frame's heightmap (what ``Runtime.step_camera`` builds), kept for the target's z."""
        from .camera import from_rgbd

        if frame.intrinsics is None or frame.pose is None:
            raise EdgeqError(
                "a camera frame needs both intrinsics (3x3) and pose (4x4); one of them is missing"
            )
        spec = self.runtime.spec
        color, depth = from_rgbd(
            frame.color,
            frame.depth,
            frame.intrinsics,
            frame.pose,
            spec.workspace,
            spec.resolution,
            getattr(frame, "depth_scale", 1.0),
        )
        if depth.shape != tuple(spec.heightmap_size):
            raise EdgeqError(
                f"workspace {spec.workspace} at {spec.resolution} m/px gives a {depth.shape} heightmap; "
                f"the model expects {tuple(spec.heightmap_size)}"
            )
        return color, depth

    def raw_target(self, action: Action, depth: np.ndarray, stamp: float) -> Target:
        if self.track == "grasp" and action.primitive != "grasp":
            post = self.runtime.postprocessor
            key, q = post.best(self.runtime.last_coarse[1:2])  # the grasp maps only
            action = post.action((1,) + tuple(key[1:]), q, depth)
        angle = float(action.angle_deg) % self.smoothing.angle_period
        return Target(
            tuple(float(v) for v in action.position), angle, action.primitive, float(action.q), stamp
        )  # type: ignore[arg-type]
