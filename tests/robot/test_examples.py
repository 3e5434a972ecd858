"""``examples/make_bag.py`` as a user runs it: three bags of the same frames, each checked against
``Runtime.step_camera`` by the script itself, and every written bag readable again."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from edgeq.robot.bag import BagFrames

from .conftest import FIXTURES
from .scene import PERIOD_NS, START_NS

ROOT = Path(__file__).resolve().parents[2]
N = 3


def test_make_bag_writes_three_formats_that_decide_as_step_camera(tmp_path: Path) -> None:
    out = tmp_path / "bags"
    cmd = [sys.executable, str(ROOT / "examples" / "make_bag.py"), str(out), "--frames", str(N)]
    done = subprocess.run(
        cmd + ["--check", str(FIXTURES / "tiny-160.onnx")], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    paths = [Path(p) for p in lines[:3]]
    assert [p.relative_to(out).as_posix() for p in paths] == [
        "ros1.bag",
        "ros2_sqlite/ros2_sqlite.db3",
        "ros2_mcap/ros2_mcap.mcap",
    ]
    result = json.loads("\n".join(lines[3:]))
    for p in paths:
        assert result[p.name] == {"decided": N, "equal": N, "different": [], "skipped": {}}
        with BagFrames(p) as frames:
            assert [f.stamp_ns for f in frames] == [START_NS + i * PERIOD_NS for i in range(N)]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode != 0 and "exists" in again.stderr  # a bag is never written over
