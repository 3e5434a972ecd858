"""Competitor processes: paused and resumed, and gone when the benchmark ends or dies."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from edgeq.bench.load import Competitors, competitor_count
from edgeq.errors import EdgeqError


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


#: Bound on each wait for a process event: generous for a machine 3x slower than a 2-core Zen 3
#: under load 4; the waits end at the event.
BOUND = 120.0


def _until(cond, within: float = BOUND) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + within
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def _gone(pid: int, within: float = BOUND) -> bool:
    end = time.monotonic() + within
    while time.monotonic() < end:
        try:
            if _state(pid) in ("Z", "X"):
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs Linux /proc")
def test_pause_resume_and_exit() -> None:
    with Competitors(2, max_seconds=600) as comp:
        pids = [p.pid for p in comp.procs]
        assert comp.alive() == 2
        assert _until(lambda: all(_state(p) == "T" for p in pids))  # stopped until resumed
        comp.resume()
        assert _until(lambda: all(_state(p) in ("R", "S") for p in pids))
        t0 = time.process_time()
        time.sleep(0.3)
        assert time.process_time() - t0 < 0.2  # they burn their own CPU, not ours (ours: asleep)
        comp.pause()
    assert all(_gone(p) for p in pids)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")
def test_competitors_die_with_a_killed_parent(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pidfile = tmp_path / "pids"
    code = (
        "import sys, time\nfrom edgeq.bench.load import Competitors\nc = Competitors(1, "
        f"max_seconds=600).__enter__()\nopen({str(pidfile)!r}, "
        "'w').write(str(c.procs[0].pid))\ntime.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code])
    assert _until(lambda: pidfile.exists() and pidfile.read_text() != "" or parent.poll() is not None)
    child = int(pidfile.read_text())
    parent.kill()  # SIGKILL: no cleanup code runs in the parent
    parent.wait()
    assert _gone(child), "a stopped competitor outlived its killed parent"


def test_competitor_count() -> None:
    assert competitor_count(None) == 0 and competitor_count(3) == 3
    for bad in (-1, 65, 1.5, True):
        with pytest.raises(EdgeqError, match="expected 0..64"):
            competitor_count(bad)  # type: ignore[arg-type]
