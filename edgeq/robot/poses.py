"""A camera pose and a depth scale from files, as VPG calibrates them.

VPG's ``calibrate.py`` writes ``camera_pose.txt`` (the 4x4 camera-to-robot transform, 4 rows of
4 numbers) and ``camera_depth_scale.txt`` (one number: what the camera's depth units times it
give in metres, after the camera's own scale). :func:`read_pose` also takes any text file of 16
numbers, row-major. The pose must be rigid: orthonormal rotation with determinant +1 (a
reflection is refused: it would mirror the heightmap), last row ``0 0 0 1``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EdgeqError
from ..fileio import read_regular, shown

MAX_TEXT = 1 << 16


def _numbers(path: Any, what: str) -> np.ndarray:
    text = read_regular(path, f"{what} {shown(path)}", MAX_TEXT).decode("utf-8", errors="replace")
    try:
        return np.array([float(v) for v in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise EdgeqError(f"{what} {shown(path)} holds text that is not numbers") from None


def check_rigid(m: np.ndarray, what: str) -> np.ndarray:
    """``m`` as a finite rigid 4x4 with a proper rotation (det +1), or one line saying why not."""
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise EdgeqError(f"{what} is not accepted; expected a finite 4x4 camera-to-robot transform")
    rot = m[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3) or not np.allclose(m[3], (0, 0, 0, 1), atol=1e-6):
        raise EdgeqError(f"{what} is not rigid (rotation must be orthonormal, last row 0 0 0 1)")
    det = float(np.linalg.det(rot))
    if det < 0:
        raise EdgeqError(f"{what} has rotation determinant {det:.4g}: a reflection, not a camera pose")
    return m


def read_pose(path: Any) -> np.ndarray:
    """A 4x4 camera-to-robot pose from a text file of 16 numbers (VPG's ``camera_pose.txt``)."""
    v = _numbers(path, "pose file")
    if v.size != 16:
        raise EdgeqError(f"pose file {shown(path)} holds {v.size} numbers; expected 16 (a 4x4 matrix)")
    return check_rigid(v.reshape(4, 4), f"pose file {shown(path)}")


def read_depth_scale(path: Any) -> float:
    """VPG's ``camera_depth_scale.txt``: one finite number > 0."""
    v = _numbers(path, "depth scale file")
    if v.size != 1 or not np.isfinite(v[0]) or not 0 < v[0] <= 1e3:
        raise EdgeqError(
            f"depth scale file {shown(path)} holds {v.tolist()[:4]}; expected one number in (0, 1000]"
        )
    return float(v[0])


def vpg_files(folder: Any) -> Path:
    """``folder/camera_pose.txt`` when ``folder`` is a folder, else the file itself."""
    p = Path(folder)
    return p / "camera_pose.txt" if p.is_dir() else p
