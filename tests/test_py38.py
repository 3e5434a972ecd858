"""The runtime path must run on a Jetson's Python 3.8 (JetPack 5.1.x): vermin checks the syntax
and standard-library use of every runtime file needs nothing newer."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "edgeq"
RUNTIME_FILES = ["__init__.py", "spec.py", "errors.py", "fileio.py", "action.py", "geometry.py", "preprocess.py",
                 "postprocess.py", "onnx_meta.py", "runtime.py", "heightmap.py"]
RUNTIME_DIRS = ["backends", "trt"]


def _vermin() -> str:
    exe = Path(sys.executable).with_name("vermin")
    found = str(exe) if exe.is_file() else shutil.which("vermin")
    if not found:
        pytest.fail("vermin is not installed; install it with: pip install 'edgeq[dev]'")
    return found


def test_runtime_path_needs_no_python_newer_than_3_8() -> None:
    targets = [ROOT / f for f in RUNTIME_FILES if (ROOT / f).is_file()] + [ROOT / d for d in RUNTIME_DIRS]
    missing = [f for f in RUNTIME_FILES if not (ROOT / f).is_file()]
    assert not missing, f"runtime files missing: {missing}"
    cmd = [_vermin(), "--target=3.8-", "--no-tips", "--violations", *map(str, targets)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"vermin found code needing Python > 3.8:\n{proc.stdout}{proc.stderr}"
