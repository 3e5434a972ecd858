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
