"""``edgeq.runtime``: everything that runs on the robot, and nothing else.

numpy, OpenCV and ONNX Runtime only (optional accelerator libraries are imported lazily by their
backends); never torch, onnx or the CLI; Python 3.8 syntax. The toolchain (``edgeq.models``,
``export``, ``quant``, ``trt``, ``data``, ``sim``, ``train``, ``bench``, ``cli``) builds on this
package, never the reverse.

- :class:`Runtime` (``runtime.py``): heightmap in, action out, one batched call per decision;
- :class:`Action` (``action.py``), :class:`ModelSpec` (``spec.py``): the decision and the model's
  input/output contract that travels inside its file (``onnx_meta.py`` reads it);
- ``preprocess.py`` / ``postprocess.py`` / ``geometry.py``: VPG's normalisation, rotations,
  un-rotation, upsampling and argmax; ``camera.py``: heightmap from a camera frame;
- :class:`ClosedLoop` (``closed_loop.py``): decisions on the newest camera frame in a background
  thread, smoothed targets (``filters.py``: One Euro), loop figures (``loop_stats.py``);
- ``timing.py``: per-stage step timings; ``backends/``: the backend table and one file per
  backend (the torch ones import torch only when built); ``trt/``: TensorRT engines at run time.
"""

from __future__ import annotations

from .action import Action
from .closed_loop import ClosedLoop
from .runtime import Runtime
from .spec import ModelSpec

__all__ = ["Runtime", "Action", "ModelSpec", "ClosedLoop"]
