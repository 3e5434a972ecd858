"""``edgeq.Runtime``: heightmap in, action out, one batched network call per decision.

What robot code embeds (DESIGN.md section 2)::

    rt = edgeq.Runtime("fcn-160-4l.int8.onnx")            # backend="auto": fastest available
    action = rt.step(color, depth)                         # uint8 (H,W,3) RGB, float (H,W) m
    action.primitive, action.position, action.angle_deg
    rt.stats["total"].p50, rt.last_q                       # timings; Q maps (2, K, H, W)
    rt.reset()                                             # new scene: forget the last action

The model file carries its spec (``.onnx`` metadata or the ``.pt`` checkpoint), so nothing else
is needed. A step: validate, normalise, pad, resample and rotate K ways (one ``(K,4,R,R)``
batch), one backend call, undo rotations, upsample, crop, argmax; if the best action repeats the
previous one, the second best. Importing this module and running an ONNX model never imports
torch. Python 3.8 compatible.

Threads: ``step`` holds a lock, so one Runtime shared by several threads gives the same results
as serial calls (steps run one at a time). For parallel throughput build one Runtime per thread.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

from ..errors import EdgeqError
from . import backends as _backends
from .action import Action
from .postprocess import Postprocessor
from .preprocess import Preprocessor, check_heightmap
from .spec import ModelSpec
from .timing import STAGES, StageStats, StepTimer

__all__ = ["Runtime", "Action"]


class _Remembered:
    """Default of ``step(previous=...)``: use the action this runtime returned last."""

    def __repr__(self) -> str:
        return "<the runtime's previous action>"


REMEMBERED: Any = _Remembered()


class Runtime:
    """A loaded policy: ``step(color, depth) -> Action`` with per-stage timings."""

    def __init__(
        self,
        model_path: Union[str, Path],
        backend: str = "auto",
        threads: Optional[int] = None,
        stats_window: int = 1000,
        **options: Any,
    ) -> None:
        if not isinstance(backend, str):
            raise EdgeqError(f"backend must be a name (str), got {type(backend).__name__}")
        self.model_path = Path(model_path)
        self.backend, self.spec, self.file_info = _backends.create(backend, self.model_path, threads, **options)
        self._setup(stats_window)

    @classmethod
    def from_module(cls, model: Any, spec: ModelSpec, threads: Optional[int] = None, stats_window: int = 1000) -> Runtime:
        """A Runtime on an in-memory torch module (e.g. a network being trained); switches it to eval()."""
        from .backends.torch_backend import TorchBackend

        rt = cls.__new__(cls)
        rt.model_path = Path(f"<{type(model).__name__}>")
        rt.backend = TorchBackend(rt.model_path, spec, threads, module=model)
        rt.spec, rt.file_info = spec, {"precision": "fp32"}
        rt._setup(stats_window)
        return rt

    def _setup(self, stats_window: int) -> None:
        self.preprocessor = Preprocessor(self.spec)
        self.postprocessor = Postprocessor(self.spec)
        self._batch = np.empty(self.preprocessor.batch_shape, dtype=np.float32)
        self._lock = threading.RLock()
        self._timer = StepTimer(stats_window)
        self._coarse: Optional[np.ndarray] = None
        self._q: Optional[np.ndarray] = None
        self.previous_action: Optional[Action] = None

    # -- the decision step --------------------------------------------------------------------
    def step(self, color: np.ndarray, depth: np.ndarray, previous: Any = REMEMBERED) -> Action:
        """One decision on an RGB-D heightmap (uint8 RGB ``(H,W,3)``, float metres ``(H,W)``).

        ``previous``: the action executed last, whose exact repeat is replaced by the second
        best; by default the action this runtime returned last (``None``: no such rule).
        """
        if previous is not REMEMBERED and previous is not None and not isinstance(previous, Action):
            raise EdgeqError(f"previous must be an edgeq Action or None, got {type(previous).__name__}")
        with self._lock:
            t0 = time.perf_counter()
            color, depth = check_heightmap(color, depth, self.spec.heightmap_size)
            pre = self.preprocessor
            batch = pre.rotate(pre.normalized(color, depth), out=self._batch)
            t1 = time.perf_counter()
            net_out = self.backend.infer(batch)
            t2 = time.perf_counter()
            if not np.isfinite(net_out).all():
                bad = int(net_out.size - np.isfinite(net_out).sum())
                raise EdgeqError(
                    f"backend {self.backend.name} returned {bad} non-finite Q value(s) (NaN/inf) "
                    f"for '{self.model_path.name}'; the model or its quantization is broken"
                )
            prev = self.previous_action if previous is REMEMBERED else previous
            action, coarse = self.postprocessor.decide(net_out, depth, prev)
            t3 = time.perf_counter()
            self._coarse, self._q = coarse, None
            self.previous_action = action
            self._timer.record(t1 - t0, t2 - t1, t3 - t2)
            return action

    __call__ = step

    def step_camera(
        self,
        color_img: np.ndarray,
        depth_img: np.ndarray,
        intrinsics: np.ndarray,
        camera_pose: np.ndarray,
        previous: Any = REMEMBERED,
    ) -> Action:
        """One decision on a camera frame: builds the heightmap (VPG get_heightmap) then steps."""
        from .camera import from_rgbd

        color, depth = from_rgbd(color_img, depth_img, intrinsics, camera_pose, self.spec.workspace, self.spec.resolution)
        if depth.shape != tuple(self.spec.heightmap_size):
            raise EdgeqError(
                f"workspace {self.spec.workspace} at {self.spec.resolution} m/px gives a {depth.shape} heightmap; "
                f"the model expects {tuple(self.spec.heightmap_size)}"
            )
        return self.step(color, depth, previous)

    def reset(self) -> None:
        """Forget the previous action (a new scene) and the last Q maps; timings are kept."""
        with self._lock:
            self.previous_action = None
            self._coarse = self._q = None

    # -- results ------------------------------------------------------------------------------
    @property
    def last_coarse(self) -> Optional[np.ndarray]:
        """``(2, K, o, o)`` coarse Q maps of the last step, in the heightmap frame."""
        return self._coarse

    @property
    def last_q(self) -> Optional[np.ndarray]:
        """``(2, K, H, W)`` Q maps of the last step (push, grasp), computed on first access."""
        with self._lock:
            if self._q is None and self._coarse is not None:
                self._q = self.postprocessor.full_q(self._coarse)
            return self._q

    @property
    def stats(self) -> Dict[str, StageStats]:
        """Per stage (preprocess, inference, postprocess, total): last/mean/p50/p90/p99 ms, hz."""
        return self._timer.summary()

    def timings(self, stage: str = "total") -> List[float]:
        """Milliseconds of ``stage`` for each step in the stats window, oldest first."""
        if stage not in STAGES:
            raise EdgeqError(f"unknown stage '{stage}'; valid: {', '.join(STAGES)}")
        return self._timer.samples(stage)

    def stats_text(self) -> str:
        return self._timer.format()

    def reset_stats(self) -> None:
        self._timer.reset()

    # -- lifetime -----------------------------------------------------------------------------
    def describe(self) -> str:
        return f"{self.spec.arch} on {self.backend.describe()} ({self.model_path.name})"

    def close(self) -> None:
        with self._lock:
            self.backend.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Runtime({self.describe()})"
