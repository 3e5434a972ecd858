"""Measure the simulator's cost per call (the figures in docs/sim.md).

``python -m edgeq.sim.profile [scenes]`` resets ``scenes`` random 10-block scenes and in each
times one heightmap, one push (from 5 cm behind a block, towards it) and one grasp (at a block's
centroid), and prints the medians in ms: wall-clock, and the process's CPU time (which stays
meaningful on a machine shared with other jobs).
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from typing import Any, Callable, Dict, List, Tuple

from .world import SimEnv


def measure(scenes: int = 20, seed: int = 0, num_objects: int = 10) -> Dict[str, Tuple[float, float]]:
    """(wall, CPU) median ms per reset, heightmap, push and grasp over ``scenes`` random scenes."""
    times: Dict[str, List[Tuple[float, float]]] = {"reset": [], "heightmap": [], "push": [], "grasp": []}

    def timed(name: str, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        w, c = time.perf_counter(), time.process_time()
        out = fn(*args, **kw)
        times[name].append(((time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3))
        return out

    with SimEnv(seed=seed, num_objects=num_objects) as env:
        for i in range(scenes):
            timed("reset", env.reset, seed=seed + i)
            timed("heightmap", env.heightmap)
            if not env.objects:
                continue
            angle = 2 * math.pi * i / scenes
            (x, y, _), _ = env.pose(env.objects[0].name)
            start = (x - 0.05 * math.cos(angle), y - 0.05 * math.sin(angle), 0.0)
            timed("push", env.push, start, angle)
            (x, y, z), _ = env.pose(env.objects[-1].name)
            timed("grasp", env.grasp, (x, y, z), angle)
    return {
        k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v))
        for k, v in times.items()
        if v
    }


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    for name, (wall, cpu) in measure(n).items():
        print(f"{name:10s} wall {wall:7.1f} ms  cpu {cpu:7.1f} ms  (medians of {n})")
