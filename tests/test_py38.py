"""The runtime path must run on a Jetson's Python 3.8 (JetPack 5.1.x): vermin checks the syntax
and standard-library use of every file the robot runs. The set of files is found mechanically:
the whole ``edgeq/runtime/`` folder, plus every other edgeq module that importing it loads (the
shared helpers), plus the robot-side CLI modules listed in ``edgeq.cli.ROBOT_MODULES`` when present."""

from __future__ import annotations

import subprocess
from pathlib import Path

from dev_tools import dev_tool
from fresh_import import modules_after

PKG = Path(__file__).resolve().parents[1] / "edgeq"


def _vermin() -> str:
    return dev_tool("vermin")


def _robot_files() -> list:
    code = (
        "import importlib, pkgutil\n"
        "import edgeq.runtime\n"
        "for m in pkgutil.walk_packages(edgeq.runtime.__path__, 'edgeq.runtime.'):\n"
        "    importlib.import_module(m.name)\n"
        "try:\n"
        "    import edgeq.cli as c\n"
        "    for m in getattr(c, 'ROBOT_MODULES', ()):\n"
        "        importlib.import_module(m)\n"
        "except ImportError:\n"
        "    pass\n"
    )
    loaded = modules_after(code)
    files = {Path(f) for n, f in loaded.items() if (n == "edgeq" or n.startswith("edgeq.")) and f}
    files |= set((PKG / "runtime").rglob("*.py"))
    return sorted(files)


def test_runtime_path_needs_no_python_newer_than_3_8() -> None:
    files = _robot_files()
    assert PKG / "runtime" / "runtime.py" in files and PKG / "errors.py" in files
    cmd = [_vermin(), "--target=3.8-", "--no-tips", "--violations", *map(str, files)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"vermin found code needing Python > 3.8:\n{proc.stdout}{proc.stderr}"
