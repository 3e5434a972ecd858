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

import dataclasses
import os
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from ..errors import EdgeqError, first_line
from . import backends as _backends
from .action import Action
from .backends.base import q_maps
from .bounds import MAX_STATS_WINDOW, max_heightmap_depth, whole
from .onnx_meta import read_spec
from .postprocess import Postprocessor
from .preprocess import Preprocessor, check_heightmap
from .refine import Mode, RefineOptions, Refiner, StepRecord, parse_request
from .refine.twin import draft_beside, draft_of
from .spec import ModelSpec
from .timing import STAGES, StageStats, StepTimer

__all__ = ["Runtime", "Action"]


class _Remembered:
    """Default of ``step(previous=...)``: use the action this runtime returned last."""

    def __repr__(self) -> str:
        return "<the runtime's previous action>"


REMEMBERED: Any = _Remembered()


def _check_args(model_path: Any, backend: Any, stats_window: Any) -> Tuple[Path, int]:
    """The Runtime's own arguments, checked at the boundary: a model path (its file is checked by
    the reader of its kind), a backend name, ``stats_window`` within :data:`MAX_STATS_WINDOW`
    (the bound ClosedLoop and LoopStats take)."""
    if isinstance(model_path, bytes) or not isinstance(model_path, (str, os.PathLike)):
        raise EdgeqError(
            f"model_path must be a file path (str or Path), got {type(model_path).__name__} {model_path!r}"[
                :200
            ]
        )
    if not isinstance(backend, str):
        raise EdgeqError(f"backend must be a name (str), got {type(backend).__name__}")
    window = whole("stats_window", stats_window, 1, MAX_STATS_WINDOW, "steps")
    return Path(model_path), window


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
        position: str = "object",
        **options: Any,
    ) -> None:
        """``refine``: ``"auto"`` (the INT8 file's own mode: cell re-scoring where its network
        allows, else whole rotations; with ``backend="auto"`` also the faster exact path of this
        machine, refined INT8 or the fp32 twin alone), ``"cells"``, ``"adaptive"``, ``"twin"``
        (the fp32 twin alone), ``"draft"`` (the policy's draft file beside ``model_path`` runs
        instead and proposes, the policy's float cells decide: ``edgeq distill``, ``edgeq
        calibrate --draft``), ``0`` / ``"off"`` (plain INT8) or ``k`` (re-score the k best
        rotations); ``refine_backend``: the twin's backend (``auto``: TensorRT FP16 beside a
        TensorRT INT8 model, else the fastest fp32 backend here). ``position``: where an action
        goes, ``"object"`` (edgeq's rule: cell centres, the object's centre for a grasp) or
        ``"vpg"`` (VPG's own ``primitive_position``: the pixel's corner, its height + z min).
        ``options``: the backend's."""
        from .target import check_position_rule

        self.position = check_position_rule(position)
        self.model_path, stats_window = _check_args(model_path, backend, stats_window)
        threads = _backends.check_threads(threads)  # an int from here on (np.int64(2) included) or None
        if parse_request(refine).word == "draft" and self.model_path.suffix.lower() == ".onnx":
            spec, info = read_spec(self.model_path)  # the policy's file: its draft runs instead
            self.model_path = draft_of(self.model_path, info, spec.num_rotations)
        # one auto rule: the row chosen is the row whose options are checked and which is built
        self.backend, self.spec, self.file_info = _backends.open_backend(
            backend, self.model_path, threads, **options
        )
        self.refiner: Any = None
        try:
            self.backend.verify()
            self.refiner = Refiner(
                self.model_path,
                self.spec,
                self.file_info,
                self.backend.name,
                RefineOptions(  # one decision rule, plain and refined
                    refine, refine_backend, threads, stats_window, Postprocessor(self.spec, self.position)
                ),
            )
            self.path_note = ""
            if (
                backend.strip().lower() == "auto"
                and not self.refiner.request.forced
                and self.refiner.mode.refines
            ):
                self._choose_path(threads, RefineOptions(refine, refine_backend, threads, stats_window))
        except BaseException:
            self.backend.close()
            if self.refiner is not None:
                self.refiner.close()
            raise
        self._setup(stats_window)

    def _choose_path(self, threads: Optional[int], options: RefineOptions) -> None:
        """The measured choice among this machine's exact paths (:func:`.refine.refiner.choose_path`):
        refined INT8, the fp32 twin alone, and where the policy's draft lies beside the INT8 file,
        the draft; a chosen draft replaces this Runtime's model and refine stage."""
        from .refine.refiner import DRAFT_PATH, choose_path

        draft, skipped = None, ""
        entry = self.refiner.entry
        if self.refiner.file.int8 and not self.refiner.file.draft and entry is not None:
            path = draft_beside(self.model_path, entry)
            if path.is_file():
                try:
                    draft = self._open_draft(path, threads, options)
                except EdgeqError as e:  # a draft that does not open is no candidate: said, not fatal
                    skipped = f"; the draft '{path.name}' beside it is not a candidate: {first_line(e)}"
        try:
            self.path_note, choice = choose_path(self.backend, self.refiner, threads, draft)
        except BaseException:
            if draft is not None:
                draft.close()
            raise
        self.path_note += skipped
        if draft is None:
            return
        if choice != DRAFT_PATH:
            draft.close()
            return
        self.backend.close()
        self.refiner.close()
        self.model_path, self.backend, self.refiner = draft.path, draft.backend, draft.refiner
        self.spec, self.file_info = draft.spec, draft.info

    def _open_draft(self, path: Path, threads: Optional[int], options: RefineOptions) -> Any:
        """The draft beside this INT8 file, opened as a proposer of its policy (a file that is no
        refining draft of it is a one-line error)."""
        from .refine.refiner import Proposer

        opened, spec, info = _backends.open_backend("auto", path, threads)
        try:
            post = Postprocessor(spec, self.position)
            opts = dataclasses.replace(options, refine="auto", post=post)
            refiner = Refiner(path, spec, info, opened.name, opts)
        except BaseException:
            opened.close()
            raise
        if not (refiner.file.draft and refiner.mode.refines):
            refiner.close()
            opened.close()
            raise EdgeqError(f"'{path.name}' is not a draft file (edgeq calibrate --draft makes one)")
        return Proposer(path, opened, refiner, spec, info)

    @property
    def refine_mode(self) -> Mode:
        """The mode a step runs (a value: ``.kind``, ``.label``, ``.bound``, ...)."""
        return self.refiner.mode

    @property
    def refine_note(self) -> str:
        return self.refiner.note

    @classmethod
    def from_module(
        cls, model: Any, spec: ModelSpec, threads: Optional[int] = None, stats_window: int = 1000
    ) -> Runtime:
        """A Runtime on an in-memory torch module (e.g. a network being trained); switches it to eval()."""
        from .backends.torch_backend import TorchBackend

        if not isinstance(spec, ModelSpec):
            raise EdgeqError(f"spec must be an edgeq ModelSpec, got {type(spec).__name__}")
        rt = cls.__new__(cls)
        rt.model_path, stats_window = _check_args(Path(f"<{type(model).__name__}>"), "torch", stats_window)
        threads = _backends.check_threads(threads)
        rt.backend = TorchBackend(rt.model_path, spec, threads, loaded=model)
        rt.backend.verify()
        rt.spec, rt.file_info = spec, {"precision": "fp32"}
        rt.refiner, rt.path_note, rt.position = (
            Refiner(rt.model_path, spec, rt.file_info, "torch", RefineOptions("off")),
            "",
            "object",
        )
        rt._setup(stats_window)
        return rt

    def _setup(self, stats_window: int) -> None:
        self.preprocessor = Preprocessor(self.spec)
        self.postprocessor = self.refiner.post  # one decision rule for plain and refined steps
        self._batch = np.empty(self.preprocessor.batch_shape, dtype=np.float32)
        self._lock = threading.RLock()
        self._timer = StepTimer(stats_window)
        self._coarse: Optional[np.ndarray] = None
        self._q: Optional[np.ndarray] = None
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
            # the depth range too (bounds.max_heightmap_depth, also calibration data's rule)
            color, depth = check_heightmap(color, depth, self.spec.heightmap_size, self.spec.workspace)
            pre = self.preprocessor
            batch = pre.rotate(pre.normalized(color, depth), out=self._batch)
            t1 = time.perf_counter()
            refiner = self.refiner
            net_out = q_maps(self.backend if refiner.uses_int8 else refiner.twin, batch)
            t2 = time.perf_counter()
            if not np.isfinite(net_out).all():
                bad = int(net_out.size - np.isfinite(net_out).sum())
                raise EdgeqError(
                    f"backend {self.backend.name} returned {bad} non-finite Q value(s) (NaN/inf) "
                    f"for '{self.model_path.name}'; the model or its quantization is broken"
                )
            prev = self.previous_action if previous is REMEMBERED else previous
            refine_s: Optional[float] = None
            if refiner.mode.refines:
                action, coarse, rec = refiner.decide(batch, net_out, depth, prev)
                action = dataclasses.replace(action, rescored=rec.rotations)
                refine_s = rec.float_seconds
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
        color, depth = from_rgbd(
            color_img,
            depth_img,
            intrinsics,
            camera_pose,
            self.spec.workspace,
            self.spec.resolution,
            depth_scale,
        )  # checks intrinsics, pose, scale
        if depth.shape != tuple(self.spec.heightmap_size):
            raise EdgeqError(
                f"workspace {self.spec.workspace} at {self.spec.resolution} m/px gives a "
                f"{depth.shape} heightmap; "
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

    @property
    def last_refined(self) -> Optional[StepRecord]:
        """What the re-scoring stage did in the last step (None: no refined step yet)."""
        return self.refiner.last

    def refine_stats(self) -> Dict[str, Any]:
        """The re-scoring stage over the stats window: mode, steps, rotations touched, cell
        blocks and float work (rotation-equivalents) per step."""
        return self.refiner.stats()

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
            text += (
                f"\nrefine      {self.refiner.mode.label}: float work {r['float_work_mean']:.2f} "
                f"rotation-equivalents per step (max {r['float_work_max']:.2f}); "
                f"{r['rotations_mean']:.2f} of {self.spec.num_rotations}"
                " rotations touched on average"
            )
        return text

    def reset_stats(self) -> None:
        self._timer.reset()
        self.refiner.reset_stats()

    # -- lifetime -----------------------------------------------------------------------------
    def describe(self) -> str:
        """Several short lines: the model and backend, the refine stage, the path choice (after
        :meth:`close`, what they were when it closed)."""
        if self._closed:
            return self._closed_description
        lines = [f"{self.spec.arch} ({self.model_path.name}) on {self.backend.describe()}"]
        extra = self.refiner.describe()
        if extra:
            lines.append(extra)
        if self.path_note:
            lines.append(self.path_note)
        return "\n".join(lines)

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed_description = self.describe() + "\n(closed)"
                self._closed = True
                self.backend.close()
                self.refiner.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Runtime({'; '.join(self.describe().splitlines())})"


def check_camera(intrinsics: Any, camera_pose: Any) -> None:
    """Finite pinhole intrinsics with fx, fy > 0, and a finite rigid 4x4 camera-to-robot pose
    (one implementation: :func:`edgeq.runtime.camera.check_camera`)."""
    from .camera import check_camera as check

    check(intrinsics, camera_pose)
