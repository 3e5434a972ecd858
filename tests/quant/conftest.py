"""One exported fcn-160-4l shared by the calibration tests (exporting is the slow part)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fp32_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from edgeq.export import export_onnx
    from edgeq.models.checkpoint import init_checkpoint

    d = tmp_path_factory.mktemp("fp32")
    ckpt = init_checkpoint(d / "fcn.pt", "fcn-160-4l", seed=0)
    return export_onnx(ckpt, d / "fcn.onnx", parity_batch=1).path
