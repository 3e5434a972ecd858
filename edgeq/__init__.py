"""edgeq: deploy push-and-grasp Q-network policies (VPG family) on robots' edge computers.

``import edgeq`` is light: it pulls in neither torch nor onnxruntime. ``edgeq.Runtime`` (numpy,
OpenCV, ONNX Runtime) is what robot code embeds; the model zoo, export, calibration and training
(torch) live in submodules imported on demand.
"""

from __future__ import annotations

from typing import Any

from .version import __version__

__all__ = ["Runtime", "Action", "ModelSpec", "ClosedLoop", "EdgeqError", "__version__"]


def __getattr__(name: str) -> Any:  # PEP 562: lazy public names
    if name in ("Runtime", "Action"):
        from .runtime import runtime

        return getattr(runtime, name)
    if name == "ClosedLoop":
        from .runtime.closed_loop import ClosedLoop

        return ClosedLoop
    if name == "ModelSpec":
        from .runtime.spec import ModelSpec

        return ModelSpec
    if name == "EdgeqError":
        from .errors import EdgeqError

        return EdgeqError
    raise AttributeError(f"module 'edgeq' has no attribute {name!r}")
