"""Training logs in VPG's folder format (docs/design.md §8), plus what resuming needs.

A run folder::

    config.json                                  the TrainConfig (resume continues with it)
    progress.log                                 one human-readable line every few iterations
    training.png                                 grasp / push success over iterations
    data/color-heightmaps/%06d.0.color.png       state of iteration i, BGR uint8 (VPG)
    data/depth-heightmaps/%06d.0.depth.png       uint16, metres * 100000 (VPG)
    data/final-heightmaps/%06d.{color,depth}.png the scene after iteration i's action when a new
                                                 scene followed (s' of that transition; edgeq)
    info/camera-intrinsics.txt, camera-pose.txt, camera-depth-scale.txt,
         heightmap-resolution.txt, heightmap-boundaries.txt
    transitions/executed-action.log.txt          per iteration: 0 push / 1 grasp, rotation, y, x
    transitions/reward-value.log.txt             per iteration: reward
    transitions/label-value.log.txt              per iteration: Q-learning target y
    transitions/predicted-value.log.txt          per iteration: Q(s, a) when acting
    transitions/is-exploit.log.txt               per iteration: 1 greedy, 0 exploration
    transitions/grasp-success.log.txt            per grasp: iteration, success (0/1)
    transitions/push-success.log.txt             per push: iteration, heightmap changed (0/1)
    transitions/clearance.log.txt                per new scene: iteration after which it began
    models/latest.pt, models/snapshot-%06d.pt    edgeq checkpoints
    models/resume.pt                             optimizer, target net, replay, counters, RNGs

Log rows are space-separated numbers, one per line, readable with ``numpy.loadtxt``. Every
image is written atomically; logs are appended and cut back to the last checkpoint on resume.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

# VPG's PNG codec (one implementation, shared with the data readers); re-exported under the trainer's names.
from ..data.vpg_format import quantize_depth
from ..data.vpg_format import read_pair as read_heightmap
from ..data.vpg_format import write_pair as write_heightmap
from ..errors import EdgeqError
from ..fileio import atomic_write_text
from ..runtime.spec import ModelSpec

__all__ = ["RunLogger", "quantize_depth", "read_heightmap", "read_log", "success_rates", "write_heightmap"]

PER_ITERATION_LOGS = ("executed-action", "reward-value", "label-value", "predicted-value", "is-exploit")
EVENT_LOGS = ("grasp-success", "push-success", "clearance")
LOG_COLUMNS = {"executed-action": 4, "grasp-success": 2, "push-success": 2}  # others: 1


def _fmt(v: Union[int, float, bool]) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def read_log(run_dir: Union[str, Path], name: str) -> np.ndarray:
    """A transitions log as a 2-D float array (rows x columns; 0 rows when empty)."""
    path = Path(run_dir) / "transitions" / f"{name}.log.txt"
    if not path.is_file():
        raise EdgeqError(f"'{path}' does not exist; is '{run_dir}' an edgeq/VPG training run folder?")
    rows = [line.split() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if not rows:
        return np.zeros((0, LOG_COLUMNS.get(name, 1)))
    return np.array(rows, dtype=np.float64).reshape(len(rows), -1)


@dataclass(frozen=True)
class IterationRow:
    """What one iteration logs: the executed action's ``key`` (primitive, rotation, row, col), its
    ``reward``, the target ``label``, the ``predicted`` Q, whether it was an ``exploit`` step and
    whether the primitive succeeded (``success``)."""

    key: Tuple[int, int, int, int]
    reward: float
    label: float
    predicted: float
    exploit: bool
    success: bool


class RunLogger:
    """Writes one training run's heightmaps, transitions and info files."""

    def __init__(self, run_dir: Union[str, Path]) -> None:
        self.dir = Path(run_dir)
        self.color_dir = self.dir / "data" / "color-heightmaps"
        self.depth_dir = self.dir / "data" / "depth-heightmaps"
        self.final_dir = self.dir / "data" / "final-heightmaps"
        self.info_dir = self.dir / "info"
        self.transitions_dir = self.dir / "transitions"
        self.models_dir = self.dir / "models"
        for d in (
            self.color_dir,
            self.depth_dir,
            self.final_dir,
            self.info_dir,
            self.transitions_dir,
            self.models_dir,
        ):
            d.mkdir(parents=True, exist_ok=True)
        for name in PER_ITERATION_LOGS + EVENT_LOGS:
            self._path(name).touch()

    def _path(self, name: str) -> Path:
        return self.transitions_dir / f"{name}.log.txt"

    # -- info/ -------------------------------------------------------------------------------
    def write_info(self, spec: ModelSpec) -> None:
        """VPG's info files. The simulator has no camera: it renders the heightmap directly as an
        exact orthographic top view of the known object poses, and the files say so."""
        (xmin, _), (ymin, _), _ = spec.workspace
        res = spec.resolution
        no_camera = (
            "# No camera: edgeq's simulator renders the heightmap directly (exact orthographic top view).\n"
        )
        ortho = np.array([[1 / res, 0, -xmin / res], [0, 1 / res, -ymin / res], [0, 0, 1]])
        atomic_write_text(
            self.info_dir / "camera-intrinsics.txt",
            no_camera + "# This matrix maps robot-frame (x, y, 1) to heightmap (col, row, 1); it is not a "
            "pinhole model.\n" + "\n".join(" ".join(repr(float(v)) for v in row) for row in ortho) + "\n",
        )
        atomic_write_text(
            self.info_dir / "camera-pose.txt",
            no_camera
            + "# Identity: the heightmap frame is the robot frame.\n"
            + "\n".join(" ".join(repr(float(v)) for v in row) for row in np.eye(4))
            + "\n",
        )
        atomic_write_text(
            self.info_dir / "camera-depth-scale.txt",
            no_camera + "# Depth heightmaps hold metres above the table.\n1.0\n",
        )
        atomic_write_text(self.info_dir / "heightmap-resolution.txt", f"{res!r}\n")
        atomic_write_text(
            self.info_dir / "heightmap-boundaries.txt",
            "\n".join(f"{lo!r} {hi!r}" for lo, hi in spec.workspace) + "\n",
        )

    # -- heightmaps --------------------------------------------------------------------------
    def state_paths(self, iteration: int, final: bool = False) -> Tuple[Path, Path]:
        if final:
            return (
                self.final_dir / f"{iteration:06d}.color.png",
                self.final_dir / f"{iteration:06d}.depth.png",
            )
        return (
            self.color_dir / f"{iteration:06d}.0.color.png",
            self.depth_dir / f"{iteration:06d}.0.depth.png",
        )

    def save_state(self, iteration: int, color: np.ndarray, depth: np.ndarray, final: bool = False) -> None:
        write_heightmap(*self.state_paths(iteration, final), color, depth)

    def load_state(self, iteration: int, final: bool = False) -> Tuple[np.ndarray, np.ndarray]:
        return read_heightmap(*self.state_paths(iteration, final))

    # -- transitions/ ------------------------------------------------------------------------
    def _append(self, name: str, values: List[Union[int, float, bool]]) -> None:
        with open(self._path(name), "a", encoding="utf-8") as f:
            f.write(" ".join(_fmt(v) for v in values) + "\n")

    def log_iteration(self, iteration: int, row: IterationRow) -> None:
        """One executed action; also its grasp-success or push-success row."""
        p, k, r, c = row.key
        self._append("executed-action", [p, k, r, c])
        self._append("reward-value", [row.reward])
        self._append("label-value", [row.label])
        self._append("predicted-value", [row.predicted])
        self._append("is-exploit", [row.exploit])
        self._append("grasp-success" if p == 1 else "push-success", [iteration, row.success])

    def log_clearance(self, iteration: int) -> None:
        self._append("clearance", [iteration])

    def truncate(self, iterations: int) -> None:
        """Cut the logs back to the first ``iterations`` iterations (resume)."""
        for name in PER_ITERATION_LOGS:
            lines = self._path(name).read_text(encoding="utf-8").splitlines()
            if len(lines) < iterations:
                raise EdgeqError(
                    f"'{self._path(name)}' has {len(lines)} rows, fewer than the {iterations} iterations "
                    "to resume from"
                )
            atomic_write_text(self._path(name), "".join(x + "\n" for x in lines[:iterations]))
        for name in EVENT_LOGS:
            lines = self._path(name).read_text(encoding="utf-8").splitlines()
            kept = [x for x in lines if x.strip() and int(float(x.split()[0])) < iterations]
            atomic_write_text(self._path(name), "".join(x + "\n" for x in kept))


def success_rates(
    run_dir: Union[str, Path], window: int = 200, last: Optional[int] = None
) -> Dict[str, np.ndarray]:
    """Per iteration t: success of the grasps / pushes among iterations (t - window, t].

    Returns ``iteration`` (1..N), ``grasp`` and ``push`` (NaN where the window holds none of that
    primitive) and ``grasp_share`` (fraction of actions that were grasps), as paper Figure 7.
    ``last`` stops at that many iterations (e.g. a snapshot's).
    """
    actions = read_log(run_dir, "executed-action")
    rewards = read_log(run_dir, "reward-value")
    n = min(len(actions), len(rewards), len(actions) if last is None else last)
    prim = actions[:n, 0].astype(int) if n else np.zeros(0, int)
    rew = rewards[:n, 0] if n else np.zeros(0)
    is_grasp, is_push = prim == 1, prim == 0
    ok_grasp, ok_push = is_grasp & (rew > 0), is_push & (rew > 0)

    def windowed(x: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
        lo = np.maximum(np.arange(1, n + 1) - window, 0)
        return c[1:] - c[lo]

    with np.errstate(invalid="ignore", divide="ignore"):
        grasp = windowed(ok_grasp) / windowed(is_grasp)
        push = windowed(ok_push) / windowed(is_push)
        share = windowed(is_grasp) / np.minimum(np.arange(1, n + 1), window)
    return {"iteration": np.arange(1, n + 1), "grasp": grasp, "push": push, "grasp_share": share}
