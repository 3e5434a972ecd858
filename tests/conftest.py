"""Shared test helpers. Tests build tiny inputs themselves; nothing is downloaded."""

from __future__ import annotations

import os
import tempfile
from typing import List, Tuple

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")
# auto's measured choices (edgeq.runtime.backends.autotune) are cached per test session, never in ~/.cache
os.environ["EDGEQ_CACHE"] = tempfile.mkdtemp(prefix="edgeq-test-cache-")


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture) -> callable:
    """Run the `edgeq` CLI in-process: returns (exit code, stdout, stderr)."""
    from edgeq.cli.app import main

    def _run(args: List[str]) -> Tuple[int, str, str]:
        capsys.readouterr()
        code = 0
        try:
            main([str(a) for a in args])
        except SystemExit as e:
            code = int(e.code or 0)
        out, err = capsys.readouterr()
        return code, out, err

    return _run


# The source tree's fixtures are read-only to the suite: a command that caches beside its model
# (policy states, fp32 references) must be run on a copy. Listed at the start, checked at the end.
_FIXTURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures")
_FIXTURES_AT_START = sorted(os.listdir(_FIXTURES)) if os.path.isdir(_FIXTURES) else []


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    now = sorted(os.listdir(_FIXTURES)) if os.path.isdir(_FIXTURES) else []
    new = [n for n in now if n not in _FIXTURES_AT_START]
    if new:
        session.exitstatus = 1
        print(f"\nerror: the suite wrote into tests/fixtures: {', '.join(new)} (run commands on copies)")
