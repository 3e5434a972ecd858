"""ROS bags of simulator camera frames: a ROS 1 .bag, a ROS 2 .db3 and an .mcap of the same frames.

    python examples/make_bag.py OUT [--frames 100] [--seed 0] [--check MODEL]

The frames are the simulator's tabletops seen by a pinhole camera 0.6 m above the workspace
(``tests/robot/scene.py``: colour rgb8, depth 32FC1 metres, CameraInfo, the camera pose on
``/tf_static``), written with rosbags' own writers at 30 Hz as

    OUT/ros1.bag                      ROS 1 bag
    OUT/ros2_sqlite/ros2_sqlite.db3   ROS 2 bag, sqlite3 storage
    OUT/ros2_mcap/ros2_mcap.mcap      ROS 2 bag, mcap storage

Replay any of them with ``edgeq loop MODEL --bag OUT/ros1.bag --json report.json``.
``--check MODEL`` decides every frame with ``Runtime.step_camera`` on the arrays the bags were
written from, replays each bag as ``edgeq loop --bag`` does (:func:`edgeq.robot.sessions.run_bag`,
as fast as possible) and prints, per bag, how many decisions are equal; it exits 1 if any is not.
Run it from a checkout of edgeq (it reads the scene from the tests).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any, Dict, List

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("ros1.bag", "ros2_sqlite.db3", "ros2_mcap.mcap")


def scene() -> Any:
    """``tests/robot/scene.py``: the simulator's camera frames and the rosbags writer of the tests."""
    spec = importlib.util.spec_from_file_location("edgeq_scene", ROOT / "tests" / "robot" / "scene.py")
    if spec is None or spec.loader is None:
        raise SystemExit(f"error: {ROOT / 'tests' / 'robot' / 'scene.py'} is missing (run from a checkout)")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make(out: Path, frames: List[Any], sc: Any) -> List[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in NAMES:
        target = out / name
        if target.exists() or target.with_suffix("").exists():
            raise SystemExit(f"error: {target} exists; give a new OUT folder")
        paths.append(sc.write_bag(target, frames))
    return paths


def check(model: str, backend: str, frames: List[Any], bags: List[Path], sc: Any) -> Dict[str, Any]:
    """Per bag: decisions equal to step_camera's on the written arrays (keys compared)."""
    from edgeq import Runtime
    from edgeq.robot.sessions import run_bag

    rt = Runtime(model, backend=backend)
    try:
        ref = [rt.step_camera(c, d, sc.K, sc.POSE, previous=None).key() for c, d in frames]
        out: Dict[str, Any] = {"frames": len(frames), "model": str(model), "backend": backend}
        for bag in bags:
            report = run_bag(rt, bag)
            got = [tuple(r["key"]) for r in report["decisions"]]
            equal = sum(g == r for g, r in zip(got, ref))
            out[bag.name] = {
                "decided": report["decided"],
                "equal": equal,
                "different": [i for i, (g, r) in enumerate(zip(got, ref)) if g != r],
                "skipped": {k: v for k, v in report["skipped"].items() if v},
            }
    finally:
        rt.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="a new folder for the three bags")
    p.add_argument("--frames", type=int, default=100, help="camera frames (default 100)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--check", metavar="MODEL", help="compare each bag's replay with step_camera")
    p.add_argument("--backend", default="ort-fp32", help="--check backend (default ort-fp32)")
    a = p.parse_args()
    if not 1 <= a.frames <= 10_000:
        raise SystemExit(f"error: --frames {a.frames} is not accepted; expected 1 .. 10000")
    sc = scene()
    frames = sc.camera_frames(a.frames, seed=a.seed)
    bags = make(a.out, frames, sc)
    for b in bags:
        print(b)
    if a.check:
        result = check(a.check, a.backend, frames, bags, sc)
        print(json.dumps(result, indent=1))
        if any(result[b.name]["equal"] != len(frames) for b in bags):
            sys.exit(1)


if __name__ == "__main__":
    main()
