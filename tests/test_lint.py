"""The code's own rules, checked by the suite: ruff's lint set (pyproject.toml, long lines included)
and ruff's format, on the package and the tests."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> str:
    exe = Path(sys.executable).with_name("ruff")
    found = str(exe) if exe.is_file() else shutil.which("ruff")
    if not found:
        pytest.skip("ruff is not installed (the dev extra: make setup)")
    return found


@pytest.mark.parametrize("args", [["check"], ["format", "--check"]], ids=["check", "format"])
def test_ruff_is_clean(args: list) -> None:
    proc = subprocess.run(
        [_ruff(), *args, "edgeq", "tests"], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
