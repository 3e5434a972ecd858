"""Fixtures of the robot I/O tests: the tiny committed model, the simulator's camera frames."""

from __future__ import annotations

from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"

pytest.importorskip("rosbags", reason="rosbags is not installed (pip install 'edgeq[ros]')")


@pytest.fixture(scope="module")
def rt():  # type: ignore[no-untyped-def]
    from edgeq import Runtime

    r = Runtime(FIXTURES / "tiny-160.onnx", backend="ort-fp32")
    yield r
    r.close()


@pytest.fixture(scope="module")
def frames():  # type: ignore[no-untyped-def]
    from .scene import camera_frames

    return camera_frames(6, seed=3)
