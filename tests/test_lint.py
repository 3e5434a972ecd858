"""The code's own rules, checked by the suite: ruff's lint set (pyproject.toml, long lines included)
and ruff's format, on the package and the tests."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from dev_tools import dev_tool

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("args", [["check"], ["format", "--check"]], ids=["check", "format"])
def test_ruff_is_clean(args: list) -> None:
    proc = subprocess.run(
        [dev_tool("ruff"), *args, "edgeq", "tests"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
