"""Colour and depth of one camera paired by stamp, as ``message_filters.ApproximateTimeSynchronizer``.

Colour and depth arrive as separate messages with their own stamps. :class:`Pairer` takes them
in arrival order and emits ``(colour, depth)`` pairs: each depth message is paired with the
colour message nearest to it in time, if that is within ``slop`` seconds, as soon as no nearer
colour can still come (a colour stamped at or after the depth has arrived, or the stream ended:
a camera that stamps both alike pairs with no wait). A
colour is used at most once; what is left over is counted, never paired silently: ``unpaired``
per stream, ``backwards`` (a stamp older than its stream's previous one: dropped, as a
synchronizer would leave it waiting), ``overflow`` (more than ``queue_size`` messages waiting).
Items are opaque: the stamp (ns) is given with each, so undecoded messages can wait here.
"""

from __future__ import annotations

import collections
from typing import Any, Deque, Dict, List, Optional, Tuple

from ..errors import EdgeqError

Item = Tuple[int, Any]  # (stamp ns, payload)


class Pairer:
    """Streaming approximate-time pairing of a colour and a depth stream (module docstring)."""

    def __init__(self, slop: float = 0.02, queue_size: int = 30) -> None:
        if not isinstance(slop, (int, float)) or not 0 <= slop <= 10:
            raise EdgeqError(f"slop {slop!r} s is not accepted; expected seconds in [0, 10]")
        if not isinstance(queue_size, int) or not 1 <= queue_size <= 10_000:
            raise EdgeqError(f"queue_size {queue_size!r} is not accepted; expected 1 .. 10000 messages")
        self.slop_ns = int(round(slop * 1e9))
        self.queue_size = queue_size
        self.color: Deque[Item] = collections.deque()
        self.depth: Deque[Item] = collections.deque()
        self._last: Dict[str, Optional[int]] = {"color": None, "depth": None}
        self.counts: Dict[str, int] = {
            "pairs": 0,
            "unpaired_color": 0,
            "unpaired_depth": 0,
            "backwards_color": 0,
            "backwards_depth": 0,
            "overflow": 0,
        }

    def push(self, stream: str, stamp: int, payload: Any) -> List[Tuple[Item, Item]]:
        """Add one message of ``stream`` ('color' or 'depth'); returns the pairs it completes."""
        last = self._last[stream]
        if last is not None and stamp < last:
            self.counts[f"backwards_{stream}"] += 1
            return []
        self._last[stream] = stamp
        queue = self.color if stream == "color" else self.depth
        queue.append((stamp, payload))
        if len(queue) > self.queue_size:
            queue.popleft()
            self.counts["overflow"] += 1
        return self._match(final=False)

    def finish(self) -> List[Tuple[Item, Item]]:
        """The pairs that the end of the stream completes; the rest is counted unpaired."""
        out = self._match(final=True)
        self.counts["unpaired_color"] += len(self.color)
        self.counts["unpaired_depth"] += len(self.depth)
        self.color.clear()
        self.depth.clear()
        return out

    def _match(self, final: bool) -> List[Tuple[Item, Item]]:
        out = []
        while self.depth:
            d = self.depth[0][0]
            while self.color and self.color[0][0] < d - self.slop_ns:  # too old for this or any later depth
                self.color.popleft()
                self.counts["unpaired_color"] += 1
            # colour stamps only grow: once the newest is at or after d, no later colour is nearer
            if not final and (not self.color or self.color[-1][0] < d):
                break
            within = [i for i, (c, _) in enumerate(self.color) if abs(c - d) <= self.slop_ns]
            if not within:
                self.depth.popleft()
                self.counts["unpaired_depth"] += 1
                continue
            best = min(within, key=lambda i: (abs(self.color[i][0] - d), i))
            for _ in range(best):  # colours older than the chosen one: no later depth is nearer to them
                self.color.popleft()
                self.counts["unpaired_color"] += 1
            out.append((self.color.popleft(), self.depth.popleft()))
            self.counts["pairs"] += 1
        return out
