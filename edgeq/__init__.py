"""edgeq: deploy push-and-grasp Q-network policies (VPG family) on robots' edge computers.

``import edgeq`` is light: it pulls in neither torch nor onnxruntime. ``edgeq.Runtime`` (numpy,
OpenCV, ONNX Runtime) is what robot code embeds; the model zoo, export, calibration and training
(torch) live in submodules imported on demand. The runtime imports nothing above it: the two
toolchain functions it calls (the checkpoint reader, the torch2trt conversion) are found through
:mod:`edgeq.providers`, whose finder below imports the module that registers each, on first use.
"""

from __future__ import annotations

from typing import Any

from . import providers as _providers
from .version import __version__

__all__ = ["Runtime", "Action", "ModelSpec", "ClosedLoop", "EdgeqError", "__version__"]


def _find_provider(role: str) -> None:
    """Import the toolchain module that registers ``role`` in :mod:`edgeq.providers` (ImportError
    when it needs a library that is missing: torch)."""
    if role == "checkpoint":
        import edgeq.models.checkpoint  # noqa: F401  (registers load; imports torch)
    elif role == "torch2trt":
        import edgeq.export.torch2trt  # noqa: F401  (registers convert)


_providers.add_finder(_find_provider)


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
