"""``edgeq.Runtime``: heightmap in, action out, one batched network call per decision.

What robot code embeds (docs/design.md §2)::

    rt = edgeq.Runtime("fcn-160-4l.int8.onnx")            # backend="auto": fastest available
    action = rt.step(color, depth)                         # uint8 (H,W,3) RGB, float (H,W) m
    action.primitive, action.position, action.angle_deg
    rt.stats["total"].p50, rt.last_q                       # timings; Q maps (2, K, H, W)
    rt.reset()                                             # new scene: forget the last action

An INT8 file made by ``edgeq calibrate`` names its float twin (the fp32 model it came from); by
default (``refine="auto"``) a step then re-scores the rotations the INT8 error could confuse
with the twin and decides on the float maps (:mod:`edgeq.runtime.refine`), so the INT8 file
decides like its fp32 policy. ``refine=0`` runs plain INT8; ``refine=k`` re-scores the k best.

The model file carries its spec (``.onnx`` metadata or the ``.pt`` checkpoint), so nothing else
is needed. A step: validate, normalise, pad, resample and rotate K ways (one ``(K,4,R,R)``
batch), one backend call, undo rotations, upsample, crop, argmax; if the best action repeats the
previous one, the second best. Importing this module and running an ONNX model never imports
torch. Python 3.8 compatible.

Threads: ``step`` holds a lock, so one Runtime shared by several threads gives the same results
as serial calls (steps run one at a time). For parallel throughput build one Runtime per thread.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import threading
import time
from pathlib import Path
from typing import Any, Deque, Dict, List, Optional, Union

import numpy as np

from ..errors import EdgeqError
from . import backends as _backends
from .action import Action
from .bounds import max_heightmap_depth
from .postprocess import Postprocessor
from .preprocess import Preprocessor, check_heightmap
from .refine import Refined, RefinePolicy, open_twin, parse_refine, refined_decision, twin_entry
from .spec import ModelSpec
from .timing import STAGES, StageStats, StepTimer

__all__ = ["Runtime", "Action"]


class _Remembered:
    """Default of ``step(previous=...)``: use the action this runtime returned last."""

    def __repr__(self) -> str:
        return "<the runtime's previous action>"


REMEMBERED: Any = _Remembered()

MAX_STATS_WINDOW = 10**7


def _check_args(model_path: Any, backend: Any, stats_window: Any) -> Path:
    if isinstance(model_path, bytes) or not isinstance(model_path, (str, os.PathLike)):
        raise EdgeqError(f"model_path must be a file path (str or Path), got {type(model_path).__name__} {model_path!r}"[:200])
    if not isinstance(backend, str):
        raise EdgeqError(f"backend must be a name (str), got {type(backend).__name__}")
    if isinstance(stats_window, bool) or not isinstance(stats_window, int) or not 1 <= stats_window <= MAX_STATS_WINDOW:
        raise EdgeqError(f"stats_window {stats_window!r} is not accepted; expected a whole number of steps 1 .. {MAX_STATS_WINDOW:,}")
    return Path(model_path)


def _check_options(name: str, options: Dict[str, Any]) -> None:
    """Refuse keyword options the backend does not read (each class lists its own ``OPTIONS``)."""
    allowed = tuple(_backends.backend_info(name).load_class().OPTIONS)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise EdgeqError(
            f"unknown option(s) {', '.join(unknown)} for backend '{name}'; it accepts: {', '.join(allowed) or 'none'}"
        )


class Runtime:
    """A loaded policy: ``step(color, depth) -> Action`` with per-stage timings."""

    def __init__(
        self,
        model_path: Union[str, Path],
        backend: str = "auto",
        threads: Optional[int] = None,
        stats_window: int = 1000,
        refine: Union[str, int] = "auto",
        refine_backend: str = "auto",
        **options: Any,
    ) -> None:
        """``refine``: ``"auto"`` (adaptive re-scoring when the INT8 file names its float twin,
        else none), ``"adaptive"``, ``0`` / ``"off"`` (plain INT8) or ``k`` (re-score the k best
        rotations); ``refine_backend``: the twin's backend (``auto``: TensorRT FP16 beside a
        TensorRT INT8 model, else the fastest fp32 backend here). ``options``: the backend's."""
        self.model_path = _check_args(model_path, backend, stats_window)
        if not isinstance(refine_backend, str):
            raise EdgeqError(f"refine_backend must be a backend name (str), got {type(refine_backend).__name__}")
        if options:
            _check_options(_backends.resolve(backend, self.model_path).name, options)
        self.backend, self.spec, self.file_info = _backends.create(backend, self.model_path, threads, **options)
        self.float_backend: Any = None
        try:
            self.backend.verify()
            self.refine_policy = self._open_refine(refine, refine_backend, threads)
        except BaseException:
            self.backend.close()
            if self.float_backend is not None:
                self.float_backend.close()
            raise
        self._setup(stats_window)

    def _open_refine(self, refine: Any, refine_backend: str, threads: Optional[int]) -> RefinePolicy:
        """The re-scoring policy of this file and ``refine``; opens the float twin when it is used."""
        word, k = parse_refine(refine, self.spec.num_rotations)
        precision = str(self.file_info.get("precision", "fp32"))
        is_int8 = precision.startswith("int8")
        entry = twin_entry(self.file_info, self.model_path.name) if is_int8 else None
        self.refine_note = ""
        if word == "off" or (word == "auto" and entry is None):
            if is_int8 and word == "auto":
                self.refine_note = "plain INT8: the file names no float twin (made with --refine 0 or by an older edgeq)"
            return RefinePolicy("off")
        if not is_int8:
            raise EdgeqError(f"refine={refine!r} re-scores an INT8 model with its float twin; '{self.model_path.name}' is {precision}")
        if entry is None:
            raise EdgeqError(
                f"'{self.model_path.name}' names no float twin to re-score with (made with --refine 0 or by an older "
                "edgeq); re-run edgeq calibrate, or run plain INT8 with refine=0"
            )
        self.float_backend = open_twin(self.model_path, entry, self.spec, self.backend.name, refine_backend, threads)
        if word == "fixed":
            return RefinePolicy("fixed", k)
        if word == "adaptive" and entry.get("bound") is None:
            raise EdgeqError(f"'{self.model_path.name}' has no measured adaptive bound (calibrated without held-out "
                             "states); give refine=k")
        if word == "auto" and (entry.get("bound") is None or entry.get("default") == "fixed"):  # the file's default
            return RefinePolicy("fixed", int(entry.get("default_k", 4)))
        cap = min(self.spec.num_rotations, int(entry.get("max_rotations", self.spec.num_rotations)))
        return RefinePolicy("adaptive", cap, float(entry["bound"]))

    @classmethod
    def from_module(cls, model: Any, spec: ModelSpec, threads: Optional[int] = None, stats_window: int = 1000) -> Runtime:
        """A Runtime on an in-memory torch module (e.g. a network being trained); switches it to eval()."""
        from .backends.torch_backend import TorchBackend

        if not isinstance(spec, ModelSpec):
            raise EdgeqError(f"spec must be an edgeq ModelSpec, got {type(spec).__name__}")
        rt = cls.__new__(cls)
        rt.model_path = Path(f"<{type(model).__name__}>")
        _check_args(rt.model_path, "torch", stats_window)
        rt.backend = TorchBackend(rt.model_path, spec, threads, loaded=model)
        rt.backend.verify()
        rt.spec, rt.file_info = spec, {"precision": "fp32"}
        rt.float_backend, rt.refine_policy, rt.refine_note = None, RefinePolicy("off"), ""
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
        self.last_refined: Optional[Refined] = None
        self._rescored: Deque[int] = collections.deque(maxlen=int(stats_window))
        self.previous_action: Optional[Action] = None
        self._closed = False
        ws = self.spec.workspace
        # VPG's heightmaps hold heights inside the workspace (points above zmax are dropped);
        # allow 10x that (sensor noise, stacked clutter), refuse what can only be a unit mix-up.
        self.max_depth = max_heightmap_depth(ws)  # edgeq.runtime.bounds: also calibration data's rule

    # -- the decision step --------------------------------------------------------------------
    def step(self, color: np.ndarray, depth: np.ndarray, previous: Any = REMEMBERED) -> Action:
        """One decision on an RGB-D heightmap (uint8 RGB ``(H,W,3)``, float metres ``(H,W)``).

        ``previous``: the action executed last, whose exact repeat is replaced by the second
        best; by default the action this runtime returned last (``None``: no such rule).
        """
        if previous is not REMEMBERED and previous is not None and not isinstance(previous, Action):
            raise EdgeqError(f"previous must be an edgeq Action or None, got {type(previous).__name__}")
        with self._lock:
            self._check_open()
            t0 = time.perf_counter()
            color, depth = check_heightmap(color, depth, self.spec.heightmap_size)
            top = float(depth.max()) if depth.size else 0.0
            if top > self.max_depth:
                raise EdgeqError(
                    f"depth max {top:.4g} m is not a height above the table in this workspace "
                    f"(z extent {self.spec.workspace[2][1] - self.spec.workspace[2][0]:g} m); accepted: 0 .. {self.max_depth:g} m "
                    "(metres, not millimetres)"
                )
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
            refine_s: Optional[float] = None
            if self.refine_policy.active:
                action, coarse, rec = refined_decision(
                    self.postprocessor, batch, net_out, self.float_backend.infer, self.refine_policy, depth, prev,
                    pad_to_full=not self.float_backend.any_batch,
                )
                action = dataclasses.replace(action, rescored=rec.rotations)
                refine_s = rec.float_seconds
                self.last_refined = rec
                self._rescored.append(len(rec.rotations))
            else:
                action, coarse = self.postprocessor.decide(net_out, depth, prev)
            t3 = time.perf_counter()
            self._coarse, self._q = coarse, None
            self.previous_action = action
            self._timer.record(t1 - t0, t2 - t1, t3 - t2 - (refine_s or 0.0), refine_s)
            return action

    __call__ = step

    def step_camera(
        self,
        color_img: np.ndarray,
        depth_img: np.ndarray,
        intrinsics: np.ndarray,
        camera_pose: np.ndarray,
        previous: Any = REMEMBERED,
        depth_scale: float = 1.0,
    ) -> Action:
        """One decision on a camera frame: builds the heightmap (VPG get_heightmap) then steps.
        ``depth_scale``: metres per depth-image unit (VPG's camera_depth_scale.txt; 0.001 for mm)."""
        from .camera import from_rgbd

        self._check_open()
        color, depth = from_rgbd(color_img, depth_img, intrinsics, camera_pose, self.spec.workspace,
                                 self.spec.resolution, depth_scale)  # checks intrinsics, pose, scale
        if depth.shape != tuple(self.spec.heightmap_size):
            raise EdgeqError(
                f"workspace {self.spec.workspace} at {self.spec.resolution} m/px gives a {depth.shape} heightmap; "
                f"the model expects {tuple(self.spec.heightmap_size)}"
            )
        return self.step(color, depth, previous)

    def _check_open(self) -> None:
        if self._closed:
            raise EdgeqError(f"this Runtime on '{self.model_path.name}' is closed; create a new one")

    def reset(self) -> None:
        """Forget the previous action (a new scene) and the last Q maps; timings are kept."""
        with self._lock:
            self.previous_action = None
            self._coarse = self._q = None

    # -- results ------------------------------------------------------------------------------
    @property
    def last_coarse(self) -> Optional[np.ndarray]:
        """``(2, K, o, o)`` coarse Q maps of the last step, in the heightmap frame (a refined step:
        the float twin's maps on the re-scored rotations, ``last_refined.rotations``, INT8 elsewhere)."""
        return self._coarse

    def refine_stats(self) -> Dict[str, Any]:
        """The re-scoring stage over the stats window: mode, steps, rotations re-scored (mean, max)."""
        counts = list(self._rescored)
        out: Dict[str, Any] = {"mode": self.refine_policy.mode, "steps": len(counts)}
        if self.refine_policy.mode == "adaptive":
            out["bound"] = self.refine_policy.bound
        if counts:
            out.update(rotations_mean=float(np.mean(counts)), rotations_max=int(max(counts)))
        return out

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
        text = self._timer.format()
        r = self.refine_stats()
        if r.get("steps"):
            text += f"\nrefine      {r['mode']}: {r['rotations_mean']:.2f} of {self.spec.num_rotations} rotations re-scored on average (max {r['rotations_max']})"
        return text

    def reset_stats(self) -> None:
        self._timer.reset()
        self._rescored.clear()

    # -- lifetime -----------------------------------------------------------------------------
    def describe(self) -> str:
        text = f"{self.spec.arch} on {self.backend.describe()} ({self.model_path.name})"
        if self.refine_policy.active:
            text += f"; {self.refine_policy.describe()} on {self.float_backend.describe()}"
        elif self.refine_note:
            text += f"; {self.refine_note}"
        return text

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self.backend.close()
                if self.float_backend is not None:
                    self.float_backend.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Runtime({self.describe()})"


def check_camera(intrinsics: Any, camera_pose: Any) -> None:
    """Finite pinhole intrinsics with fx, fy > 0, and a finite rigid 4x4 camera-to-robot pose
    (one implementation: :func:`edgeq.runtime.camera.check_camera`)."""
    from .camera import check_camera as check

    check(intrinsics, camera_pose)
