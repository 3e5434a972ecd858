"""The README's instructions are real: its first commands, its quick-start model, its robot-code example."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from edgeq.data import SynthSource

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _blocks(lang: str) -> list:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_readme_opens_with_setup_and_test_commands() -> None:
    first = re.search(r"```(\w*)\n(.*?)```", README, flags=re.S)
    assert first is not None
    commands = [line.split("#")[0].strip() for line in first.group(2).splitlines() if line.strip()]
    assert commands == ["make setup", "make setup-ros", "make test"]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert [line for line in ci if line.startswith("make ")] == commands  # CI runs what the README says


def test_quick_start_model_ships_with_the_project() -> None:
    assert "edgeq/zoo/fcn-160-4l.pt" in README
    assert (ROOT / "edgeq" / "zoo" / "fcn-160-4l.pt").is_file()


def test_robot_code_example_runs_on_the_shipped_model(tmp_path: Path) -> None:
    from edgeq.export import export_onnx

    onnx_path = export_onnx(
        ROOT / "edgeq" / "zoo" / "fcn-160-4l.pt", tmp_path / "m.onnx", parity_batch=2
    ).path
    code = _blocks("python")[0]
    assert 'Runtime("export/fcn-160-4l.int8.onnx"' in code
    code = code.replace("export/fcn-160-4l.int8.onnx", str(onnx_path))
    color, depth = SynthSource(4, seed=0)[1]
    scope = {"color": color, "depth": depth}
    exec(compile(code, "README.md", "exec"), scope)  # the example as a user would paste it
    action = scope["action"]
    assert action.primitive in ("push", "grasp") and 0 <= action.rotation < 16
    row, col = action.pixel
    x, y, z = action.position
    # edgeq.runtime.target: within one coarse cell (16 px) of the chosen cell's centre; z the height
    # at the target (a grasp) or at least the cell's own height (a push's safe z)
    cx, cy = (col + 0.5) * 0.002 - 0.724, (row + 0.5) * 0.002 - 0.224
    assert abs(x - cx) <= 16 * 0.002 + 1e-9 and abs(y - cy) <= 16 * 0.002 + 1e-9
    tr, tc = int((y + 0.224) // 0.002), int((x + 0.724) // 0.002)
    if action.primitive == "grasp":
        assert np.isclose(z, depth[tr, tc] - 0.0001, atol=1e-6)
    else:
        assert (x, y) == pytest.approx((cx, cy)) and z >= depth[row, col] - 0.0001 - 1e-6
