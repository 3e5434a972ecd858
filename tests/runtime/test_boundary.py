"""The robot/toolchain boundary, checked mechanically: every module under ``edgeq/runtime/``
imports in a fresh interpreter without torch, onnx, typer or any toolchain package of edgeq."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from fresh_import import modules_after

RUNTIME = Path(__file__).resolve().parents[2] / "edgeq" / "runtime"
FORBIDDEN_LIBS = ("torch", "onnx", "typer", "onnxscript", "pybullet", "matplotlib")
#: edgeq modules outside edgeq.runtime that the runtime may use: the small shared helpers
#: (tests/test_layering.py: SHARED).
SHARED_HELPERS = {"edgeq", "edgeq.errors", "edgeq.fileio", "edgeq.version", "edgeq.providers"}


def runtime_modules() -> list:
    """Every module under edgeq/runtime/, found from the files (not from a hand-kept list)."""
    mods = []
    for f in sorted(RUNTIME.rglob("*.py")):
        parts = ("edgeq",) + f.relative_to(RUNTIME.parent).with_suffix("").parts
        mods.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return mods


def _imported_after(modules: list) -> set:
    return set(modules_after(f"import importlib\nfor m in {modules!r}:\n    importlib.import_module(m)\n"))


def test_runtime_folder_is_found() -> None:
    mods = runtime_modules()
    # a few that must be there: the finder itself is what the other tests rely on
    for m in (
        "edgeq.runtime",
        "edgeq.runtime.runtime",
        "edgeq.runtime.backends.ort_backend",
        "edgeq.runtime.backends.torch_backend",
        "edgeq.runtime.trt.runner",
    ):
        assert m in mods


def test_every_runtime_module_imports_without_torch_onnx_typer() -> None:
    loaded = _imported_after(runtime_modules())
    bad = [lib for lib in FORBIDDEN_LIBS if lib in loaded]
    assert not bad, f"importing edgeq/runtime pulled in {bad}"


def test_runtime_imports_no_toolchain_package() -> None:
    loaded = _imported_after(runtime_modules())
    edgeq_mods = {m for m in loaded if m == "edgeq" or m.startswith("edgeq.")}
    climbing = sorted(m for m in edgeq_mods if not m.startswith("edgeq.runtime") and m not in SHARED_HELPERS)
    assert not climbing, f"edgeq.runtime imports toolchain modules: {climbing}"


def test_import_edgeq_and_runtime_names() -> None:
    code = (
        "import sys, edgeq\n"
        "from edgeq import Runtime, Action, ModelSpec\n"
        "import edgeq.runtime\n"
        "assert Runtime is edgeq.runtime.Runtime\n"
        "print('torch' in sys.modules, 'onnx' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]
