"""Camera frame -> base frame from ``/tf_static`` and ``/tf`` (a small tf2 buffer).

Each ``geometry_msgs/TransformStamped`` says where ``child_frame_id`` sits in ``header.frame_id``
(REP 103). :class:`TfBuffer` keeps, per child frame, its static transform or its dynamic ones
by stamp; :meth:`TfBuffer.lookup` walks from the camera frame up its parents to the base frame,
taking each dynamic link's newest transform at or before the frame's stamp (none yet: the frame
is skipped and counted, as a tf2 lookup would fail). A transform with NaN or a non-unit
quaternion is refused when it is added (:func:`edgeq.robot.messages.transform_matrix`).
"""

from __future__ import annotations

import bisect
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..errors import EdgeqError
from .messages import frame_id, stamp_ns, transform_matrix

MAX_CHAIN = 64  # links from the camera frame to the base frame
MAX_HISTORY = 10_000  # dynamic transforms kept per child frame (tf2 keeps 10 s)


class TfBuffer:
    """Static and dynamic transforms by child frame; :meth:`lookup` chains them."""

    def __init__(self) -> None:
        self.static: Dict[str, Tuple[str, np.ndarray]] = {}
        self.dynamic: Dict[str, Tuple[List[int], List[Tuple[str, np.ndarray]]]] = {}

    def add_message(self, msg: Any, static: bool, topic: str = "/tf") -> None:
        """Every transform of a ``tf2_msgs/TFMessage``."""
        for t in msg.transforms:
            self.add(t, static, topic)

    def add(self, t: Any, static: bool, topic: str = "/tf") -> None:
        parent, child = frame_id(t), str(t.child_frame_id).lstrip("/")
        stamp = stamp_ns(t.header.stamp)
        m = transform_matrix(t, f"{topic} {parent} -> {child} at {stamp / 1e9:.9f} s")
        if not parent or not child or parent == child:
            raise EdgeqError(
                f"{topic} transform '{parent}' -> '{child}' is not accepted; expected two frames"
            )
        if static:
            self.static[child] = (parent, m)
            return
        stamps, values = self.dynamic.setdefault(child, ([], []))
        i = bisect.bisect_right(stamps, stamp)
        stamps.insert(i, stamp)
        values.insert(i, (parent, m))
        if len(stamps) > MAX_HISTORY:
            del stamps[0], values[0]

    def _link(self, child: str, stamp: int) -> Optional[Tuple[str, np.ndarray]]:
        if child in self.static:
            return self.static[child]
        if child not in self.dynamic:
            return None
        stamps, values = self.dynamic[child]
        i = bisect.bisect_right(stamps, stamp)
        return values[i - 1] if i else None

    def frames(self) -> List[str]:
        names = set(self.static) | set(self.dynamic)
        names |= {p for p, _ in self.static.values()}
        names |= {p for _, vs in self.dynamic.values() for p, _ in vs}
        return sorted(names)

    def lookup(self, source: str, target: str, stamp: int) -> Optional[np.ndarray]:
        """4x4 taking points of frame ``source`` into frame ``target`` at ``stamp`` (ns); None when a
        link is not known yet. A chain that never reaches ``target`` is None as well."""
        m = np.eye(4)
        frame = source
        for _ in range(MAX_CHAIN):
            if frame == target:
                return m
            link = self._link(frame, stamp)
            if link is None:
                return None
            frame, step = link
            m = step @ m
        raise EdgeqError(
            f"tf chain from '{source}' toward '{target}' is longer than {MAX_CHAIN} links (a loop)"
        )
