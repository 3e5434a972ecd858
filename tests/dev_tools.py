"""Where the suite finds the dev extra's command-line tools (ruff, vermin): beside this Python
first (the project's .venv), then on PATH; missing is a failure, since `make setup` installs them."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest


def dev_tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    found = str(exe) if exe.is_file() else shutil.which(name)
    if not found:
        pytest.fail(f"{name} is not installed; install it with: pip install 'edgeq[dev]'")
    return found
